"""DROID episodes in the LeRobot layout: filters, the validation split, per-episode `T_ee_cam`.

`Episodes(root, ...)` reads a LeRobot v2.1 or v3.0 dataset (`cloak_jax.data.lerobot`): every data
file once (the columns used; frames stay in the MP4s until asked for), checks each episode's rows
(episode_index, frame_index 0..n-1, the columns info.json declares) and that its timestamps land
on its videos' frame grid, and keeps the episodes that pass, in this order:

  1. success   : DROID's success label (`Layout.success`, constant per episode) must be True
  2. calibration: with a calibration table, the episode's row must exist, have status "ok" and
                  outlier False (the paper drops ~1.7 % of DROID here); without a table the
                  dataset's own extrinsics give T_ee_cam
  3. finite    : state, actions and T_ee_cam free of NaN/inf (else skipped and counted)
  4. split     : a deterministic 5 % validation split by episode (`split_episodes`)

`Episodes.report` counts what each filter removed (`Report.details` says why, naming the file).
`Episodes.sample(e, t)` returns one frame's raw sample; frame t of an episode is the video frame
at from_timestamp + timestamp[t] (v2.1: from_timestamp = 0), and a video error names the episode
and the file. `cloak_jax.data.pipeline` turns samples into model batches.

Conventions: state and actions are 7 joint positions (rad, DROID's order) + gripper g in [0, 1]
(**0 = open, 1 = closed**, DROID's); actions are absolute joint-position targets. An action
chunk at frame t is actions[t : t + H], the last action repeated past the episode's end
(openpi's DROID padding). `T_ee_cam` maps camera-frame points (OpenCV optical frame) into the
flange frame (DROID's EE frame).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cloak_jax import transforms as tf
from cloak_jax.data.lerobot import V30, EpisodeFiles, Layout, Meta, VideoReader, read_jsonl, read_meta

ACTION_HORIZON = 16  # H: actions per chunk (openpi's DROID configs use 15-16)
STATE_DIM = 8  # 7 joints + gripper
TOLERANCE_S = 1e-4  # a frame's timestamp may miss the video's frame grid by this much (LeRobot's tolerance_s)

_CALIB_FIELDS = {"episode_index": int, "T_ee_cam_xyz": list, "T_ee_cam_quat_wxyz": list, "loss": (int, float),
                 "iterations": int, "converged": bool, "outlier": bool, "status": str}


@dataclasses.dataclass(frozen=True)
class CalibrationRow:
    """One row of the calibration table (written by the calibration CLI, one JSON line each)."""

    episode_index: int
    T_ee_cam: np.ndarray  # [4, 4] from T_ee_cam_xyz (m) and T_ee_cam_quat_wxyz
    loss: float
    iterations: int
    converged: bool
    outlier: bool
    status: str  # "ok" or the reason calibration gave up


def read_calibration_table(path: Path) -> dict[int, CalibrationRow]:
    """{episode_index: CalibrationRow} from a JSON-lines table; bad rows name line and field."""
    table = {}
    for i, row in enumerate(read_jsonl(path), start=1):
        where = f"calibration table {path}, line {i}"
        for name, typ in _CALIB_FIELDS.items():
            if name not in row:
                raise ValueError(f"{where}: field {name!r} is missing (fields: {sorted(_CALIB_FIELDS)})")
            if not isinstance(row[name], typ) or (typ is int and isinstance(row[name], bool)):
                raise ValueError(f"{where}: field {name!r} = {row[name]!r} should be {typ}")
        xyz, quat = np.asarray(row["T_ee_cam_xyz"], float), np.asarray(row["T_ee_cam_quat_wxyz"], float)
        if xyz.shape != (3,) or quat.shape != (4,):
            raise ValueError(f"{where}: T_ee_cam_xyz needs 3 numbers and T_ee_cam_quat_wxyz 4, "
                             f"got {xyz.shape} and {quat.shape}")
        norm = np.linalg.norm(quat)
        T = tf.make_T(tf.quat_wxyz_to_matrix(quat / norm) if norm > 0 else np.full((3, 3), np.nan), xyz)
        e = int(row["episode_index"])
        if e in table:
            raise ValueError(f"{where}: episode {e} appears twice; keep one row per episode")
        table[e] = CalibrationRow(e, T, float(row["loss"]), int(row["iterations"]), bool(row["converged"]),
                                  bool(row["outlier"]), str(row["status"]))
    return table


def split_key(episode_index: int, seed: int) -> float:
    """A uniform number in [0, 1) fixed by (seed, episode): the split's sort key (sha256)."""
    h = hashlib.sha256(f"cloak-split:{seed}:{episode_index}".encode()).digest()
    return int.from_bytes(h[:8], "little") / 2.0**64


def split_episodes(episode_indices, val_fraction: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode indices: the ceil(val_fraction * n) episodes with the smallest
    `split_key` are validation. Deterministic, independent of input order; at least one
    validation episode whenever val_fraction > 0 and n >= 2."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    eps = np.unique(np.asarray(list(episode_indices), np.int64))
    n_val = 0 if val_fraction == 0 or len(eps) < 2 else min(len(eps) - 1, int(np.ceil(val_fraction * len(eps))))
    order = np.argsort([split_key(int(e), seed) for e in eps], kind="stable")
    val = np.sort(eps[order[:n_val]])
    return np.setdiff1d(eps, val), val


@dataclasses.dataclass
class Report:
    """What the filters did: episode counts, and the reason each skipped episode was dropped."""

    total: int = 0
    failed: int = 0  # success label False
    uncalibrated: int = 0  # no table row, or status != "ok"
    outlier: int = 0  # table says outlier
    nonfinite: int = 0  # NaN/inf in state, actions or T_ee_cam
    empty: int = 0  # no frames
    timestamps: int = 0  # frame timestamps off the video's frame grid, or past the episode's video span
    train: int = 0
    val: int = 0
    train_frames: int = 0
    val_frames: int = 0
    skipped: dict = dataclasses.field(default_factory=dict)  # episode -> reason
    details: dict = dataclasses.field(default_factory=dict)  # episode -> what was wrong, naming the file

    def summary(self) -> str:
        bad = "".join(f", {getattr(self, k)} {what}" for k, what in (("empty", "empty"),
                      ("timestamps", "with timestamps off their video")) if getattr(self, k))
        return (f"{self.total} episodes: {self.failed} failed, {self.uncalibrated} uncalibrated, "
                f"{self.outlier} calibration outliers, {self.nonfinite} with NaN/inf{bad} -> "
                f"{self.train} train ({self.train_frames} frames), {self.val} val ({self.val_frames} frames)")


def _column(table, name: str, n: int) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(n, -1)
    return col.to_numpy(zero_copy_only=False)


class Episodes:
    """The kept episodes of a DROID-style LeRobot dataset and random access to their frames.

    root: the dataset folder (meta/info.json inside).
    calibration_table: JSON-lines file of per-episode `T_ee_cam` (see `read_calibration_table`);
      None: T_ee_cam from the dataset's extrinsics columns (`Layout.wrist_extrinsics` composed
      with `Layout.ee_pose` at frame 0; the synthetic datasets store the true pose there).
    val_fraction, split_seed: the validation split (`split_episodes`).
    action_horizon: H, actions per chunk.
    """

    def __init__(self, root: Path, calibration_table: Path | None = None, val_fraction: float = 0.05,
                 split_seed: int = 0, action_horizon: int = ACTION_HORIZON, layout: Layout = Layout()):
        if action_horizon < 1:
            raise ValueError(f"action_horizon must be >= 1, got {action_horizon}")
        self.meta: Meta = read_meta(root)
        self.root, self.layout, self.action_horizon = Path(root), layout, int(action_horizon)
        features = self.meta.info.get("features", {})
        info_path = self.root / "meta" / "info.json"
        for key in (layout.state, layout.action, layout.wrist):
            if key not in features:
                raise ValueError(f"{info_path}: feature {key!r} is not in meta/info.json (features: {sorted(features)}); "
                                 f"pass a Layout with this dataset's names")
        for key in (layout.state, layout.action):
            if list(features[key].get("shape", [])) != [STATE_DIM]:
                raise ValueError(f"{info_path}: feature {key!r} has shape {features[key].get('shape')}, Cloak needs "
                                 f"[{STATE_DIM}] (7 joint positions + gripper, DROID's); pass a Layout naming such columns")
        self.exterior_keys = tuple(k for k in layout.exterior if k in features)
        if not self.exterior_keys:
            raise ValueError(f"{info_path}: none of the exterior cameras {layout.exterior} is in meta/info.json")
        table = read_calibration_table(calibration_table) if calibration_table is not None else None
        if table is None and not {layout.wrist_extrinsics, layout.ee_pose} <= set(features):
            missing = sorted({layout.wrist_extrinsics, layout.ee_pose} - set(features))
            raise ValueError(f"{info_path} has no {missing[0]!r} feature to derive T_ee_cam from (it needs "
                             f"{layout.wrist_extrinsics!r} and {layout.ee_pose!r}); pass calibration_table= "
                             f"(the calibration CLI's JSON-lines output)")
        self.videos = VideoReader()
        self.video_keys = (layout.wrist, *self.exterior_keys)  # the cameras this reader decodes
        groups: dict[Path, list[EpisodeFiles]] = {}
        for ep in self.meta.files.values():
            groups.setdefault(ep.data, []).append(ep)
        with ThreadPoolExecutor(max_workers=min(16, os.cpu_count() or 1)) as pool:  # pyarrow releases the GIL
            loaded = {}
            for part in pool.map(lambda item: self._load_file(item[0], item[1], table), groups.items()):
                loaded.update(part)
        rep = Report()
        kept: dict[int, dict] = {}
        for row in self.meta.episodes:
            e = int(row["episode_index"])
            ep = loaded[e]
            rep.total += 1
            if isinstance(ep, tuple):
                reason, detail = ep
                setattr(rep, reason, getattr(rep, reason) + 1)
                rep.skipped[e] = reason
                if detail:
                    rep.details[e] = detail
            else:
                kept[e] = ep
        train, val = split_episodes(list(kept), val_fraction, split_seed)
        self._splits = {"train": train, "val": val}
        self._ep = kept
        # frame tables per split: record i of a split is (episode, frame)
        self._rows = {}
        for name, eps in self._splits.items():
            lens = [kept[int(e)]["length"] for e in eps]
            self._rows[name] = (np.repeat(eps, lens).astype(np.int32),
                                np.concatenate([np.arange(n) for n in lens] or [np.zeros(0)]).astype(np.int32))
        rep.train, rep.val = len(train), len(val)
        rep.train_frames, rep.val_frames = len(self._rows["train"][0]), len(self._rows["val"][0])
        self.report = rep

    def _load_file(self, path: Path, group: list[EpisodeFiles], table) -> dict[int, dict | tuple]:
        """The episodes whose rows are in one data file (v2.1: one episode; v3.0: many)."""
        lay, feats, v30 = self.layout, self.meta.info.get("features", {}), self.meta.version == V30
        names = ", ".join(str(ep.episode_index) for ep in group[:5]) + (" ..." if len(group) > 5 else "")
        if not path.is_file():
            raise FileNotFoundError(f"episode {names}: data file {path} is missing; re-download it or drop the "
                                    f"episode from {self.meta.episodes_source}")
        optional = [lay.success, *lay.instructions, "task_index"]
        need = [lay.state, lay.action, "timestamp", "frame_index", "episode_index"] + (["index"] if v30 else [])
        if table is None:
            need += [lay.wrist_extrinsics, lay.ee_pose]
        need += [c for c in optional if c in feats]  # declared in info.json: must be there
        have = pq.read_schema(path).names
        for c in need:
            if c not in have:
                why = "meta/info.json declares it" if c in feats else "every LeRobot data file has it"
                raise ValueError(f"{path}: column {c!r} is missing (episode {names}; {why}); the file is damaged or "
                                 f"from another dataset: re-download it")
        t = pq.read_table(path, columns=list(dict.fromkeys(need + [c for c in optional if c in have])))
        index = t.column("index").to_numpy() if v30 else None
        out = {}
        for ep in group:
            e, n = ep.episode_index, ep.length
            if v30:
                lo, hi = ep.rows
                start = int(np.searchsorted(index, lo))
                if not np.array_equal(index[start:start + n], np.arange(lo, hi)):
                    raise ValueError(f"{path}: the rows of episode {e} (index {lo}..{hi - 1}, from "
                                     f"{self.meta.episodes_source}) are not all in this file; re-download the dataset")
                rows = t.slice(start, n)
            else:
                rows = t
            out[e] = self._load(ep, rows, path, table)
        return out

    def _load(self, ep: EpisodeFiles, t, path: Path, table) -> dict | tuple[str, str]:
        """One episode's arrays, or (skip reason, detail) when a filter drops it."""
        lay, e = self.layout, ep.episode_index
        n = t.num_rows
        if n != ep.length:
            raise ValueError(f"{path}: episode {e} has {n} rows, {self.meta.episodes_source} says length "
                             f"{ep.length}; re-download the dataset")
        if n == 0:
            return "empty", ""
        if not (t.column("episode_index").to_numpy() == e).all() or not np.array_equal(
                t.column("frame_index").to_numpy(), np.arange(n)):
            raise ValueError(f"{path}: the rows of episode {e} do not hold episode_index {e} with frame_index "
                             f"0..{n - 1}; the file is damaged or mis-indexed: re-download it")
        if lay.success in t.column_names and not bool(t.column(lay.success)[0].as_py()):
            return "failed", ""
        ts = t.column("timestamp").to_numpy().astype(np.float64)
        fps = self.meta.fps
        for key in self.video_keys:  # frame t plays at from_timestamp + timestamp[t] in its video file
            file, t0, t1 = ep.videos[key]
            if abs((t1 - t0) - n / fps) > 0.5 / fps:
                return "timestamps", (f"episode {e}: its span {t0:.4f}..{t1:.4f} s in {file} is not its {n} frames at "
                                      f"{fps:g} fps ({self.meta.episodes_source})")
            q = t0 + ts
            off = np.abs(np.rint(q * fps) / fps - q)
            # on the frame grid, and inside the episode's own span [t0, t1) (else a neighbour's frames)
            outside = (q < t0 - TOLERANCE_S) | (q > t1 - 1 / fps + TOLERANCE_S)
            if off.max() > TOLERANCE_S or outside.any():
                bad = int(np.argmax(off)) if off.max() > TOLERANCE_S else int(np.argmax(outside))
                return "timestamps", (f"episode {e}: frame {bad} at {q[bad]:.4f} s is not a frame of {file} "
                                      f"({fps:g} fps, the episode spans {t0:.4f}..{t1:.4f} s there; timestamps "
                                      f"in {path})")
        if table is not None:
            cal = table.get(e)
            if cal is None or cal.status != "ok":
                return "uncalibrated", ""
            if cal.outlier:
                return "outlier", ""
            T_ee_cam = cal.T_ee_cam
        else:
            T_base_ee = tf.pose6_to_T(_column(t, lay.ee_pose, n)[0])
            T_base_cam = tf.pose6_to_T(_column(t, lay.wrist_extrinsics, n)[0])
            T_ee_cam = tf.invert_T(T_base_ee) @ T_base_cam
        state = _column(t, lay.state, n).astype(np.float32)
        action = _column(t, lay.action, n).astype(np.float32)
        for name, x in ((lay.state, state), (lay.action, action)):
            if x.shape != (n, STATE_DIM):
                raise ValueError(f"{path}: episode {e}: {name} has shape {x.shape}, expected ({n}, {STATE_DIM}) "
                                 f"(7 joints + gripper)")
        if not (np.isfinite(state).all() and np.isfinite(action).all() and np.isfinite(T_ee_cam).all()):
            return "nonfinite", ""
        prompts = [str(t.column(c)[0].as_py()) for c in lay.instructions if c in t.column_names]
        prompts = [p for p in prompts if p.strip()]
        if not prompts and "task_index" in t.column_names:  # LeRobot's task list
            prompts = [self.meta.tasks.get(int(t.column("task_index")[0].as_py()), "")]
        if not any(p.strip() for p in prompts):
            prompts = list(self.meta.episodes[e].get("tasks", [])) or [""]
        return {"length": n, "state": state, "action": action, "T_ee_cam": T_ee_cam.astype(np.float32),
                "prompts": tuple(prompts), "timestamp": ts.astype(np.float32), "files": ep}

    # ------------------------------------------------------------------ access

    def episodes(self, split: str) -> np.ndarray:
        """Episode indices of a split ("train" or "val"), sorted."""
        if split not in self._splits:
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        return self._splits[split]

    def split_digest(self, split: str) -> str:
        """A 16-hex-digit fingerprint of a split: which episodes it keeps and their lengths
        (it changes with the validation split, the calibration table's kept episodes and the
        dataset's episode list; not with edits that keep every episode's length)."""
        eps = self.episodes(split)
        lens = [self._ep[int(e)]["length"] for e in eps]
        return hashlib.sha256(np.asarray([eps, lens], np.int64).tobytes()).hexdigest()[:16]

    def num_frames(self, split: str) -> int:
        self.episodes(split)
        return len(self._rows[split][0])

    def episode(self, e: int) -> dict:
        """The kept episode's arrays: length, state [n, 8], action [n, 8], T_ee_cam [4, 4], prompts."""
        if e not in self._ep:
            why = self.report.skipped.get(e, "not in the dataset")
            raise KeyError(f"episode {e} is not kept ({why})")
        return self._ep[e]

    def locate(self, split: str, i: int) -> tuple[int, int]:
        """(episode, frame) of record i of a split."""
        eps, frames = self._rows[split]
        if not 0 <= i < len(eps):
            raise IndexError(f"record {i} outside split {split!r} of {len(eps)} frames")
        return int(eps[i]), int(frames[i])

    def action_chunk(self, e: int, t: int) -> np.ndarray:
        """float32 [H, 8]: actions t .. t + H - 1, the last action repeated past the end
        ([k, H, 8] for an array of k frames t)."""
        ep = self.episode(e)
        idx = np.minimum(np.asarray(t)[..., None] + np.arange(self.action_horizon), ep["length"] - 1)
        return ep["action"][idx]

    @property
    def camera_keys(self) -> tuple[str, ...]:
        """The video features a sample reads: the wrist camera, then the exterior cameras."""
        return (self.layout.wrist, *self.exterior_keys)

    def exterior_key(self, exterior: int) -> str:
        """The exterior camera `sample(..., exterior=exterior)` reads (taken modulo how many there are)."""
        return self.exterior_keys[exterior % len(self.exterior_keys)]

    def sample(self, e: int, t: int, exterior: int = 0, prompt: int = 0, frames=None) -> dict:
        """Raw sample of frame t of episode e (images at the dataset's resolution, unnormalized).

        exterior / prompt: which exterior camera and which instruction (taken modulo how many
        the episode has). frames: where the images come from, any object with this class's
        `frame(e, t, key)` (a `cloak_jax.data.frame_cache.FrameCache`); None: the videos.
        Returns wrist, exterior uint8 [h, w, 3]; state float32 [8] (= qpos_src);
        actions float32 [H, 8]; T_ee_cam float32 [4, 4]; prompt str; episode_index, frame_index.
        """
        ep = self.episode(e)
        if not 0 <= t < ep["length"]:
            raise IndexError(f"frame {t} outside episode {e} of {ep['length']} frames")
        frames = self if frames is None else frames
        return {
            "wrist": frames.frame(e, t, self.layout.wrist),
            "exterior": frames.frame(e, t, self.exterior_key(exterior)),
            "state": ep["state"][t],
            "actions": self.action_chunk(e, t),
            "T_ee_cam": ep["T_ee_cam"],
            "prompt": ep["prompts"][prompt % len(ep["prompts"])],
            "episode_index": np.int32(e),
            "frame_index": np.int32(t),
        }

    def frame(self, e: int, t: int, key: str) -> np.ndarray:
        """uint8 [h, w, 3]: camera `key`'s frame t of kept episode e (the video frame at
        from_timestamp + timestamp[t]); a video that cannot deliver it raises naming both."""
        ep = self.episode(e)
        file, t0, _ = ep["files"].videos[key]
        q = t0 + float(ep["timestamp"][t])
        try:
            return self.videos.frame(file, int(round(q * self.meta.fps)), time_s=q)
        except (ValueError, IndexError, FileNotFoundError) as err:
            raise type(err)(f"episode {e}, frame {t}, {key}: {err}") from err

    def frames_of(self, split: str) -> tuple[np.ndarray, np.ndarray]:
        """All (state [N, 8], action [N, 8]) rows of a split's episodes (for statistics)."""
        eps = self.episodes(split)
        if len(eps) == 0:
            return np.zeros((0, STATE_DIM), np.float32), np.zeros((0, STATE_DIM), np.float32)
        return (np.concatenate([self._ep[int(e)]["state"] for e in eps]),
                np.concatenate([self._ep[int(e)]["action"] for e in eps]))
