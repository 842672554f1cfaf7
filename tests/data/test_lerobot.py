"""The LeRobot layout: files written where LeRobot puts them, frame-exact video access, bad files."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from cloak_jax.data import Layout, VideoReader, read_meta
from cloak_jax.data.lerobot import read_all_frames

from .conftest import decode_frame, write_tiny


def test_layout_files_and_meta(tiny):
    meta = read_meta(tiny)
    info = json.loads((tiny / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4 and info["total_frames"] == 20 + 12 + 9 + 15
    assert [r["length"] for r in meta.episodes] == [20, 12, 9, 15]
    assert (tiny / "data/chunk-000/episode_000002.parquet").is_file()
    assert (tiny / "videos/chunk-000/observation.images.wrist_left/episode_000003.mp4").is_file()
    t = pq.read_table(tiny / "data/chunk-000/episode_000001.parquet")
    assert t.column("frame_index").to_pylist() == list(range(12))
    assert t.column("index").to_pylist() == list(range(20, 32))  # global frame index
    assert info["features"][Layout().state]["shape"] == [8]
    assert info["features"][Layout().wrist]["dtype"] == "video"


def test_video_random_access_is_frame_exact(tiny):
    meta = read_meta(tiny)
    r = VideoReader(max_open=2)
    rng = np.random.default_rng(0)
    for e in range(4):  # random order over episodes and frames: seeks, reopenings (max_open=2)
        n = meta.episodes[e]["length"]
        for t in rng.permutation(n)[:6]:
            assert decode_frame(r.frame(meta.video_path(Layout().wrist, e), int(t))) == (e, t)
    frames = read_all_frames(meta.video_path(Layout().wrist, 2))
    assert frames.shape == (9, 36, 64, 3) and frames.dtype == np.uint8
    assert [decode_frame(f) for f in frames] == [(2, t) for t in range(9)]


def test_missing_and_corrupt_video(tiny):
    meta = read_meta(tiny)
    r = VideoReader()
    missing = meta.video_path(Layout().wrist, 1)
    missing.unlink()
    with pytest.raises(FileNotFoundError, match="episode_000001.mp4 is missing"):
        r.frame(missing, 0)
    corrupt = meta.video_path(Layout().wrist, 2)
    corrupt.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 4)
    with pytest.raises(ValueError, match="cannot be decoded"):
        r.frame(corrupt, 0)
    with pytest.raises(IndexError, match="outside video"):
        r.frame(meta.video_path(Layout().wrist, 0), 20)


def test_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        read_meta(tmp_path)
    root = write_tiny(tmp_path / "ds", lengths=(3,))
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        write_tiny(root, lengths=(3,))
