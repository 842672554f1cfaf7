"""Quantile normalization of state and actions (openpi's pi0.5 convention), with stored statistics.

    normalized = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1        (so q01 -> -1, q99 -> +1)
    x          = (normalized + 1) / 2 * (q99 - q01 + 1e-6) + q01

No clipping (openpi does not clip either; values beyond the 1st/99th percentile leave [-1, 1],
and the discrete state tokens then clip to the end bins). Statistics are per dimension over
every frame of the training split, saved as openpi's `norm_stats.json`
({"norm_stats": {"state": {"mean", "std", "q01", "q99"}, "actions": {...}}}), by default next
to the dataset: `<root>/meta/norm_stats.json`.

Delta actions (openpi's `DeltaActions` on the joints): a chunk's arm targets relative to the state
of its first frame, the gripper left absolute; `to_delta` / `from_delta` convert (the last
dimension is the gripper). Their statistics are those of the deltas over every chunk position
(openpi computes statistics after its transforms too), stored in their own file
(`default_path(root, delta=True)` = `<root>/meta/norm_stats_delta.json`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

EPS = 1e-6  # openpi's denominator guard
KEYS = ("state", "actions")


@dataclasses.dataclass(frozen=True)
class Stats:
    """Per-dimension statistics of one quantity (float32 [d] each)."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    def to_json(self) -> dict:
        return {k: np.asarray(getattr(self, k), np.float64).tolist() for k in ("mean", "std", "q01", "q99")}

    @staticmethod
    def of(x: np.ndarray) -> "Stats":
        """Statistics of rows x [n, d] (exact quantiles, numpy's linear interpolation)."""
        x = np.asarray(x, np.float64)
        if x.ndim != 2 or len(x) == 0:
            raise ValueError(f"need rows [n, d] with n >= 1 to compute statistics, got shape {x.shape}")
        q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
        f = lambda a: np.asarray(a, np.float32)  # noqa: E731
        return Stats(f(x.mean(0)), f(x.std(0)), f(q01), f(q99))


NormStats = dict[str, Stats]  # {"state": Stats, "actions": Stats}


def compute_norm_stats(state: np.ndarray, actions: np.ndarray) -> NormStats:
    """Statistics of state rows [n, 8] and action rows [n, 8] (every frame, not chunks)."""
    return {"state": Stats.of(state), "actions": Stats.of(actions)}


def default_path(root: Path, delta: bool = False) -> Path:
    return Path(root) / "meta" / ("norm_stats_delta.json" if delta else "norm_stats.json")


def to_delta(actions: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Absolute action chunk(s) [..., H, d] -> arm targets minus the state [..., d] of the chunk's
    first frame (dims 0 .. d - 2); the gripper (dim d - 1) stays absolute. float32."""
    out = np.array(actions, np.float32)
    out[..., :-1] -= np.asarray(state, np.float32)[..., None, :-1]
    return out


def from_delta(deltas: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Inverse of `to_delta`: delta chunk(s) [..., H, d] + the state [..., d] -> absolute targets."""
    out = np.array(deltas, np.float32)
    out[..., :-1] += np.asarray(state, np.float32)[..., None, :-1]
    return out


def stats_to_json(stats: NormStats) -> dict:
    """openpi's layout {"norm_stats": {"state": {...}, "actions": {...}}} (JSON-able; checkpoints)."""
    return {"norm_stats": {k: s.to_json() for k, s in stats.items()}}


def stats_from_json(raw: dict, where: str = "norm stats") -> NormStats:
    """Inverse of `stats_to_json`; errors name `where` and the missing piece."""
    raw = raw.get("norm_stats") if isinstance(raw, dict) else None
    if not isinstance(raw, dict) or not all(k in raw for k in KEYS):
        raise ValueError(f"{where}: expected {{'norm_stats': {{'state': ..., 'actions': ...}}}} (openpi's format)")
    out = {}
    for k in KEYS:
        try:
            out[k] = Stats(**{f: np.asarray(raw[k][f], np.float32) for f in ("mean", "std", "q01", "q99")})
        except KeyError as e:
            raise ValueError(f"{where}: norm_stats[{k!r}] lacks field {e}") from e
    return out


def save_norm_stats(stats: NormStats, path: Path, source: dict | None = None) -> Path:
    """Write openpi's norm_stats.json; `source` (JSON-able, e.g. the split's digest) is stored
    under the extra key "source", which openpi's reader ignores."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = stats_to_json(stats)
    if source is not None:
        raw["source"] = source
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(raw, indent=2))
    os.replace(tmp, path)  # atomic: a reader never sees half a file
    return path


def norm_stats_source(path: Path) -> dict | None:
    """The "source" record `save_norm_stats` stored in the file (None: none, e.g. openpi's own file)."""
    path = Path(path)
    if not path.is_file():
        return None
    src = json.loads(path.read_text()).get("source")
    return src if isinstance(src, dict) else None


def load_norm_stats(path: Path) -> NormStats:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"normalization statistics {path} are missing; compute them with "
                                f"cloak_jax.data.write_norm_stats(DataConfig(root=...)) "
                                f"(experiments/make_dataset.py writes them)")
    return stats_from_json(json.loads(path.read_text()), str(path))


def normalize(x: np.ndarray, s: Stats) -> np.ndarray:
    """Quantile-normalize x [..., d] (float32)."""
    return ((np.asarray(x, np.float32) - s.q01) / (s.q99 - s.q01 + EPS) * 2.0 - 1.0).astype(np.float32)


def unnormalize(y: np.ndarray, s: Stats) -> np.ndarray:
    """Inverse of `normalize`."""
    return ((np.asarray(y, np.float32) + 1.0) / 2.0 * (s.q99 - s.q01 + EPS) + s.q01).astype(np.float32)
