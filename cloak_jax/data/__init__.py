"""Episode data: DROID's LeRobot layout, a synthetic source-embodiment dataset, the input pipeline.

    lerobot.py    the file layout: `LeRobotWriter`, `read_meta`, `VideoReader` (opencv MP4)
    episodes.py   `Episodes`: filters (success, calibration outliers, NaN), 5 % validation split,
                  per-episode T_ee_cam, raw samples with clamped action chunks
    normalization.py  quantile statistics (openpi's norm_stats.json) and (un)normalization
    pipeline.py   `DataConfig`, `make_loader`: grain loader yielding the batch contract below
    synthetic.py  MuJoCo tabletop pick-and-place with the source embodiment, scripted expert
    figure.py     `batch_sheet`: a PNG of one batch as the model sees it

The batch contract is in `cloak_jax.data.pipeline`'s docstring (and `BATCH_KEYS`).
"""

from cloak_jax.data.episodes import (
    ACTION_HORIZON,
    CalibrationRow,
    Episodes,
    Report,
    read_calibration_table,
    split_episodes,
)
from cloak_jax.data.figure import batch_sheet
from cloak_jax.data.lerobot import Layout, LeRobotWriter, VideoReader, read_meta
from cloak_jax.data.normalization import (
    Stats,
    compute_norm_stats,
    load_norm_stats,
    normalize,
    save_norm_stats,
    stats_from_json,
    stats_to_json,
    unnormalize,
)
from cloak_jax.data.pipeline import (
    BATCH_KEYS,
    DataConfig,
    Loader,
    ensure_norm_stats,
    make_loader,
    open_episodes,
    write_norm_stats,
)

__all__ = [
    "ACTION_HORIZON", "BATCH_KEYS", "CalibrationRow", "DataConfig", "Episodes", "Layout", "LeRobotWriter", "Loader",
    "Report", "Stats", "VideoReader", "batch_sheet", "compute_norm_stats", "ensure_norm_stats", "load_norm_stats",
    "make_loader",
    "normalize", "open_episodes", "read_calibration_table", "read_meta", "save_norm_stats", "split_episodes",
    "stats_from_json", "stats_to_json", "unnormalize", "write_norm_stats",
]
