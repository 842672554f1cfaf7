"""A dataset's video frames decoded once into memory-mapped .npy files, for fast random access.

Training reads frames in random order; decoding an MP4 frame by seeking costs ~10 ms of a core
(docs/benchmarks.md), which starves a small model on a GPU. `FrameCache.build` decodes every kept
episode's videos once, front to back (no seeks, episodes in parallel threads: opencv releases
the GIL), into one uint8 [N, h, w, 3] array per camera; `FrameCache.open` maps them, and a frame
is then a page-cache read, shared by every process that trains on the same dataset.

    cache = FrameCache.build(episodes, "out/data/sim/frame_cache")   # once (or DataConfig.frame_cache)
    cache = FrameCache.ensure(episodes, "out/data/sim/frame_cache")  # open it, building it first if missing
    episodes.sample(e, t, frames=cache)                              # same sample, no decoding

A cache belongs to one dataset state: `index.json` holds a fingerprint of the kept episodes
(indices, lengths) and of every episode's video span (file, from/to timestamps, the file's size
and modification time), and `open(..., episodes)`
refuses a cache whose fingerprint differs (the dataset was regenerated or re-downloaded), naming
the fix. Disk: h * w * 3 bytes per frame and camera (180 x 320: 173 kB).

Several trainers on one dataset (the variants side by side) may start together: `ensure` holds
an exclusive lock on `<root>.lock` (POSIX `flock`) while it checks for the cache and builds it,
so one process builds and the others wait and open the result. (Two unsynchronized `build`s
into one folder delete each other's files mid-write.)
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

INDEX = "index.json"
VERSION = 1


def _all_episodes(episodes) -> list[int]:
    return sorted(int(e) for split in ("train", "val") for e in episodes.episodes(split))


def _file_name(camera_key: str) -> str:
    return camera_key.replace("/", "_") + ".npy"


def fingerprint(episodes) -> str:
    """16 hex digits: the kept episodes, their lengths and every video file's size and mtime."""
    h = hashlib.sha256()
    for e in _all_episodes(episodes):
        h.update(f"{e}:{episodes.episode(e)['length']};".encode())
        for key in episodes.camera_keys:
            file, t0, t1 = episodes.episode(e)["files"].videos[key]  # v3.0: a span of a shared file
            st = os.stat(file)
            h.update(f"{key}:{Path(file).name}:{t0}:{t1}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


class FrameCache:
    """Memory-mapped decoded frames of a dataset's kept episodes (see the module docstring)."""

    def __init__(self, root: Path, index: dict):
        self.root, self.index = Path(root), index
        self._offset = {int(e): int(o) for e, o in index["offsets"].items()}
        self._length = {int(e): int(n) for e, n in index["lengths"].items()}
        self._arrays = {key: np.load(self.root / _file_name(key), mmap_mode="r") for key in index["cameras"]}

    def __getstate__(self) -> dict:  # grain worker processes re-map the files
        return {"root": str(self.root), "index": self.index}

    def __setstate__(self, state: dict) -> None:
        self.__init__(Path(state["root"]), state["index"])

    @classmethod
    def open(cls, root: Path, episodes=None) -> "FrameCache":
        """Map the cache at `root`; with `episodes`, refuse it unless it was built from their current files."""
        root = Path(root)
        path = root / INDEX
        if not path.is_file():
            raise FileNotFoundError(f"no frame cache at {root} ({INDEX} missing): build it with "
                                    f"FrameCache.build(episodes, {str(root)!r})")
        index = json.loads(path.read_text())
        if index.get("version") != VERSION:
            raise ValueError(f"frame cache {root} has version {index.get('version')}, this code reads {VERSION}: "
                             f"delete the folder and build it again")
        if episodes is not None:
            now = fingerprint(episodes)
            if index["fingerprint"] != now or list(index["cameras"]) != list(episodes.camera_keys):
                raise ValueError(f"frame cache {root} was built from another state of the dataset (fingerprint "
                                 f"{index['fingerprint']}, the dataset's now {now}): delete the folder and build "
                                 f"it again (FrameCache.build)")
        return cls(root, index)

    @classmethod
    def ensure(cls, episodes, root: Path, threads: int | None = None, progress: bool = True) -> "FrameCache":
        """The cache at `root` for these episodes, built first if it has no index (one builder at a
        time across processes: the lock in the module docstring). A stale cache is refused as by `open`."""
        root = Path(root)
        root.parent.mkdir(parents=True, exist_ok=True)
        with open(root.with_name(root.name + ".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            if (root / INDEX).is_file():
                return cls.open(root, episodes)
            return cls.build(episodes, root, threads, progress)

    @classmethod
    def build(cls, episodes, root: Path, threads: int | None = None, progress: bool = True) -> "FrameCache":
        """Decode every kept episode's videos into `root` (replaced if present) and open the result."""
        root = Path(root)
        if root.exists():
            shutil.rmtree(root)
        root.mkdir(parents=True)
        eps = _all_episodes(episodes)
        lengths = {e: int(episodes.episode(e)["length"]) for e in eps}
        offsets, total = {}, 0
        for e in eps:
            offsets[e], total = total, total + lengths[e]
        first = episodes.frame(eps[0], 0, episodes.layout.wrist) if eps else np.zeros((0, 0, 3), np.uint8)
        arrays = {key: np.lib.format.open_memmap(root / _file_name(key), mode="w+", dtype=np.uint8,
                                                 shape=(total, *first.shape)) for key in episodes.camera_keys}

        def decode(e: int) -> int:
            for key, arr in arrays.items():
                for t in range(lengths[e]):  # front to back: the reader never seeks
                    img = episodes.frame(e, t, key)
                    if img.shape != first.shape:
                        raise ValueError(f"episode {e}: {key} frame {t} is {img.shape}, the cache's frames are "
                                         f"{first.shape}; every video of a dataset must have one size")
                    arr[offsets[e] + t] = img
            return lengths[e]

        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=total, desc=f"frame cache ({len(eps)} episodes)", unit="frame")
        with ThreadPoolExecutor(max_workers=threads or min(16, os.cpu_count() or 1)) as pool:
            for n in pool.map(decode, eps):
                if bar is not None:
                    bar.update(n)
        if bar is not None:
            bar.close()
        for arr in arrays.values():
            arr.flush()
        index = {"version": VERSION, "fingerprint": fingerprint(episodes), "cameras": list(episodes.camera_keys),
                 "shape": list(first.shape), "frames": total, "offsets": {str(e): o for e, o in offsets.items()},
                 "lengths": {str(e): n for e, n in lengths.items()}}
        (root / INDEX).write_text(json.dumps(index))  # written last: a half-built cache has no index
        return cls(root, index)

    def frame(self, e: int, t: int, camera_key: str) -> np.ndarray:
        """uint8 [h, w, 3]: frame t of episode e's camera `camera_key` (a copy, safe to modify);
        the signature of `Episodes.frame`, so either serves `Episodes.sample(..., frames=)`."""
        if e not in self._offset:
            raise KeyError(f"episode {e} is not in the frame cache {self.root} (built from another dataset state?)")
        if not 0 <= t < self._length[e]:
            raise IndexError(f"frame {t} outside episode {e} of {self._length[e]} frames")
        if camera_key not in self._arrays:
            raise KeyError(f"camera {camera_key!r} is not in the frame cache {self.root} "
                           f"(cameras: {sorted(self._arrays)})")
        return np.array(self._arrays[camera_key][self._offset[e] + t])
