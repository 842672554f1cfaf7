"""The LeRobot v2.1 file layout (Parquet + MP4 per chunk, `meta/` files): writer and readers.

    <root>/meta/info.json             fps, features (dtype, shape), path templates, totals
    <root>/meta/episodes.jsonl        {"episode_index", "tasks": [str], "length"} one per line
    <root>/meta/tasks.jsonl           {"task_index", "task"} one per line
    <root>/data/chunk-{c:03d}/episode_{e:06d}.parquet            one row per frame
    <root>/videos/chunk-{c:03d}/{video_key}/episode_{e:06d}.mp4  one video per camera

Column names follow LeRobot's DROID port (`shared/reference/droid.md`), collected in `Layout`.
Videos are written by opencv (`mp4v`, MPEG-4 part 2, the codec every opencv wheel can write)
and decoded by opencv (ffmpeg backend; seeking by frame index, checked frame-exact in
`tests/data/test_lerobot.py`). Note: LeRobot's own DROID upload uses AV1, which decodes only
where opencv's ffmpeg has an AV1 decoder; re-encode with ffmpeg otherwise.

Frames are RGB uint8 [h, w, 3] on both sides (opencv's BGR order stays inside this module).
"""

from __future__ import annotations

import dataclasses
import json
import threading
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CODEBASE_VERSION = "v2.1"
CHUNKS_SIZE = 1000  # episodes per chunk folder (LeRobot's default)
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


@dataclasses.dataclass(frozen=True)
class Layout:
    """Column and video names of a DROID-style LeRobot dataset (defaults: LeRobot's DROID port)."""

    state: str = "observation.state"  # [8] 7 joint positions (rad) + gripper g (0 = open, 1 = closed)
    action: str = "action"  # [8] joint-position targets (rad) + gripper target g
    wrist: str = "observation.images.wrist_left"  # wrist camera video key
    exterior: tuple[str, ...] = ("observation.images.exterior_1_left", "observation.images.exterior_2_left")
    # per-frame wrist-camera pose in the robot base frame, [x, y, z, euler_xyz] (DROID's 6-vector)
    wrist_extrinsics: str = "camera_extrinsics.wrist_left"
    # per-frame end-effector (flange) pose in the base frame, same 6-vector convention
    ee_pose: str = "observation.state.cartesian_position"
    success: str = "is_episode_successful"  # bool, constant over an episode
    instructions: tuple[str, ...] = ("language_instruction", "language_instruction_2", "language_instruction_3")


def chunk_of(episode_index: int) -> int:
    return episode_index // CHUNKS_SIZE


def data_path(root: Path, episode_index: int) -> Path:
    return Path(root) / DATA_PATH.format(episode_chunk=chunk_of(episode_index), episode_index=episode_index)


def video_path(root: Path, video_key: str, episode_index: int) -> Path:
    return Path(root) / VIDEO_PATH.format(episode_chunk=chunk_of(episode_index), video_key=video_key,
                                          episode_index=episode_index)


# ----------------------------------------------------------------------------- video


def write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    """frames: uint8 [n, h, w, 3] RGB -> an MP4 at `path` (opencv, mp4v)."""
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"write_video: frames must be uint8 [n, h, w, 3] RGB, got {frames.dtype} {frames.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"opencv cannot open a video writer for {path} (codec mp4v)")
    try:
        for f in frames:
            writer.write(np.ascontiguousarray(f[..., ::-1]))
    finally:
        writer.release()


class VideoReader:
    """Random access to frames of MP4 files, keeping up to `max_open` captures open (LRU).

    Thread-safe: each thread keeps its own captures (opencv releases the GIL while decoding, so
    grain's reader threads decode in parallel). Errors name the file and what to do.
    """

    def __init__(self, max_open: int = 8):
        self.max_open = max_open
        self._local = threading.local()

    def __getstate__(self) -> dict:  # picklable for grain's worker processes: captures stay behind
        return {"max_open": self.max_open}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["max_open"])

    def _captures(self) -> OrderedDict:
        if not hasattr(self._local, "caps"):
            self._local.caps = OrderedDict()
        return self._local.caps

    def _open(self, path: Path) -> tuple[cv2.VideoCapture, list]:
        caps = self._captures()
        key = str(path)
        if key in caps:
            caps.move_to_end(key)
            return caps[key]
        if not path.is_file():
            raise FileNotFoundError(f"video file {path} is missing; re-download or regenerate the episode, "
                                    f"or remove it from meta/episodes.jsonl")
        cap = cv2.VideoCapture(key)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        if not cap.isOpened() or n <= 0:
            cap.release()
            raise ValueError(f"video file {path} cannot be decoded (corrupt or unsupported codec); "
                             f"re-encode it (e.g. ffmpeg -i in.mp4 -c:v mpeg4 out.mp4) or regenerate it")
        entry = (cap, [n, -1])  # [frame count, index of the next frame a read() returns]
        caps[key] = entry
        while len(caps) > self.max_open:
            caps.popitem(last=False)[1][0].release()
        return entry

    def frame(self, path: Path, index: int) -> np.ndarray:
        """uint8 [h, w, 3] RGB: frame `index` of the video at `path`."""
        path = Path(path)
        cap, st = self._open(path)
        n = st[0]
        if not 0 <= index < n:
            raise IndexError(f"frame {index} is outside video {path} ({n} frames); the video and its "
                             f"Parquet file disagree in length: regenerate the episode")
        if st[1] != index:  # sequential reads skip the seek
            cap.set(cv2.CAP_PROP_POS_FRAMES, int(index))
        ok, bgr = cap.read()
        if not ok:
            st[1] = -1
            raise ValueError(f"decoding frame {index} of {path} failed (truncated or corrupt file); "
                             f"regenerate or re-encode the video")
        st[1] = index + 1
        return bgr[..., ::-1].copy()


def read_all_frames(path: Path) -> np.ndarray:
    """uint8 [n, h, w, 3] RGB: every frame of one video (tests, figures)."""
    r = VideoReader(max_open=1)
    cap, st = r._open(Path(path))
    return np.stack([r.frame(path, i) for i in range(st[0])])


# ----------------------------------------------------------------------------- writer


def _feature(value: np.ndarray) -> dict:
    v = np.asarray(value)
    dtype = "string" if v.dtype.kind in "US" else str(v.dtype)
    return {"dtype": dtype, "shape": list(v.shape[1:]) or [1], "names": None}


class LeRobotWriter:
    """Writes episodes in the LeRobot v2.1 layout; `close()` writes `meta/`.

    columns: per-frame arrays with a leading axis of n frames (float/bool/str); `frame_index`,
    `episode_index`, `index`, `timestamp` and `task_index` are added. videos: uint8 [n, h, w, 3].
    """

    def __init__(self, root: Path, fps: float, robot_type: str = "franka_robotiq"):
        self.root = Path(root)
        if (self.root / "meta" / "info.json").exists():
            raise FileExistsError(f"{self.root} already holds a dataset; pick an empty directory")
        self.fps, self.robot_type = float(fps), robot_type
        self.episodes: list[dict] = []
        self.tasks: dict[str, int] = {}
        self.features: dict[str, dict] = {}
        self.n_frames = 0
        self.extra_info: dict = {}  # extra keys for meta/info.json (e.g. how a synthetic set was made)

    def add_episode(self, columns: dict[str, np.ndarray], videos: dict[str, np.ndarray], task: str) -> int:
        e = len(self.episodes)
        n = {len(v) for v in columns.values()} | {len(v) for v in videos.values()}
        if len(n) != 1:
            raise ValueError(f"episode {e}: columns and videos differ in frame count {sorted(n)}")
        n = n.pop()
        task_index = self.tasks.setdefault(task, len(self.tasks))
        table = {k: (list(v) if np.asarray(v).ndim > 1 else np.asarray(v)) for k, v in columns.items()}
        table.update(frame_index=np.arange(n, dtype=np.int64), episode_index=np.full(n, e, np.int64),
                     index=np.arange(self.n_frames, self.n_frames + n, dtype=np.int64),
                     timestamp=(np.arange(n) / self.fps).astype(np.float32),
                     task_index=np.full(n, task_index, np.int64))
        path = data_path(self.root, e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({k: pa.array(v) for k, v in table.items()}), path)
        for key, frames in videos.items():
            write_video(video_path(self.root, key, e), frames, self.fps)
        if e == 0:
            self.features = {k: _feature(v) for k, v in columns.items()}
            for key, frames in videos.items():
                self.features[key] = {"dtype": "video", "shape": list(np.asarray(frames).shape[1:]),
                                      "names": ["height", "width", "channel"],
                                      "info": {"video.fps": self.fps, "video.codec": "mp4v"}}
        self.episodes.append({"episode_index": e, "tasks": [task], "length": n})
        self.n_frames += n
        return e

    def close(self) -> Path:
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        n_videos = sum(f["dtype"] == "video" for f in self.features.values())
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type, "fps": self.fps,
            "total_episodes": len(self.episodes), "total_frames": self.n_frames,
            "total_tasks": len(self.tasks), "total_videos": n_videos * len(self.episodes),
            "total_chunks": chunk_of(max(len(self.episodes) - 1, 0)) + 1, "chunks_size": CHUNKS_SIZE,
            "splits": {"train": f"0:{len(self.episodes)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": self.features, **self.extra_info,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=2))
        _write_jsonl(meta / "episodes.jsonl", self.episodes)
        _write_jsonl(meta / "tasks.jsonl", [{"task_index": i, "task": t} for t, i in self.tasks.items()])
        return self.root


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def read_jsonl(path: Path) -> list[dict]:
    """Rows of a JSON-lines file; a bad line raises naming the file and line number."""
    rows = []
    for i, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{i} is not valid JSON ({e.msg}); fix or delete that line") from e
    return rows


@dataclasses.dataclass(frozen=True)
class Meta:
    """meta/ of a LeRobot dataset."""

    root: Path
    info: dict
    episodes: list[dict]  # episodes.jsonl rows, in file order
    tasks: dict[int, str]

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    def data_path(self, episode_index: int) -> Path:
        tmpl = self.info.get("data_path", DATA_PATH)
        c = episode_index // int(self.info.get("chunks_size", CHUNKS_SIZE))
        return self.root / tmpl.format(episode_chunk=c, episode_index=episode_index)

    def video_path(self, video_key: str, episode_index: int) -> Path:
        tmpl = self.info.get("video_path", VIDEO_PATH)
        c = episode_index // int(self.info.get("chunks_size", CHUNKS_SIZE))
        return self.root / tmpl.format(episode_chunk=c, video_key=video_key, episode_index=episode_index)


def read_meta(root: Path) -> Meta:
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset: {info_path} is missing "
                                f"(expected meta/info.json, meta/episodes.jsonl, meta/tasks.jsonl)")
    info = json.loads(info_path.read_text())
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v2"):
        raise ValueError(f"{info_path}: codebase_version {version} is not supported; this reader handles "
                         f"LeRobot's v2.x layout (convert v3.0 datasets with LeRobot's converter)")
    episodes = read_jsonl(root / "meta" / "episodes.jsonl")
    tasks = {int(r["task_index"]): str(r["task"]) for r in read_jsonl(root / "meta" / "tasks.jsonl")}
    return Meta(root, info, episodes, tasks)
