"""Episode data: DROID's LeRobot layout, a synthetic source-embodiment dataset, the input pipeline.

    lerobot.py    the file layout: `LeRobotWriter`, `read_meta`, `VideoReader` (opencv MP4)
    episodes.py   `Episodes`: filters (success, calibration outliers, NaN), 5 % validation split,
                  per-episode T_ee_cam, raw samples with clamped action chunks
    normalization.py  quantile statistics (openpi's norm_stats.json) and (un)normalization
    pipeline.py   `DataConfig`, `make_loader`: grain loader yielding the batch contract below
    synthetic.py  MuJoCo tabletop pick-and-place with the source embodiment, scripted expert

The batch figure (`batch_sheet`) is `cloak_jax.figures.data`. The batch contract is in `cloak_jax.data.pipeline`'s docstring (and `BATCH_KEYS`).
"""

import importlib

# Names are imported on first use (PEP 562), so `cloak_jax.data.normalization` (deployment, the
# toy source) loads without the loader's dependencies (grain, pyarrow, opencv).
_HOME = {
    **dict.fromkeys(("ACTION_HORIZON", "CalibrationRow", "Episodes", "Report", "read_calibration_table",
                     "split_episodes"), "episodes"),
    **dict.fromkeys(("Layout", "LeRobotWriter", "VideoReader", "read_meta"), "lerobot"),
    **dict.fromkeys(("Stats", "compute_norm_stats", "load_norm_stats", "normalize", "save_norm_stats",
                     "stats_from_json", "stats_to_json", "unnormalize", "to_delta", "from_delta"), "normalization"),
    **dict.fromkeys(("BATCH_KEYS", "DataConfig", "Loader", "ensure_norm_stats", "make_loader", "open_episodes",
                     "write_norm_stats"), "pipeline"),
}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name in _HOME:
        return getattr(importlib.import_module(f"cloak_jax.data.{_HOME[name]}"), name)
    raise AttributeError(f"module 'cloak_jax.data' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))
