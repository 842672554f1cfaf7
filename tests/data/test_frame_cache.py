"""The decoded-frame cache: the same frames and batches as decoding the videos, refused when stale."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from cloak_jax.data import DataConfig, make_loader, write_norm_stats
from cloak_jax.data.frame_cache import FrameCache
from cloak_jax.data.pipeline import open_episodes

from .conftest import decode_frame, write_tiny


@pytest.fixture
def config(tmp_path) -> DataConfig:
    root = write_tiny(tmp_path / "ds", lengths=(9, 7, 11, 8), failed=(1,))
    cfg = DataConfig(root=str(root), batch_size=4, max_token_len=96, val_fraction=0.25, read_threads=2)
    write_norm_stats(cfg)
    return cfg


def test_cached_frames_equal_decoded_frames(config, tmp_path):
    episodes = open_episodes(config)
    cache = FrameCache.build(episodes, tmp_path / "cache", threads=2, progress=False)
    kept = sorted([*episodes.episodes("train"), *episodes.episodes("val")])
    assert 1 not in kept  # the failed episode is not cached (nor trained on)
    assert cache.index["frames"] == sum(episodes.episode(int(e))["length"] for e in kept)
    for e in kept:
        for t in range(episodes.episode(int(e))["length"]):
            for key in episodes.camera_keys:
                got = cache.frame(int(e), t, key)
                np.testing.assert_array_equal(got, episodes.frame(int(e), t, key))
            assert decode_frame(cache.frame(int(e), t, episodes.layout.wrist)) == (e, t)
    reopened = FrameCache.open(tmp_path / "cache", episodes)
    np.testing.assert_array_equal(reopened.frame(int(kept[-1]), 2, episodes.layout.wrist),
                                  cache.frame(int(kept[-1]), 2, episodes.layout.wrist))
    with pytest.raises(IndexError, match="outside episode"):
        cache.frame(int(kept[0]), 99, episodes.layout.wrist)
    with pytest.raises(KeyError, match="not in the frame cache"):
        cache.frame(1, 0, episodes.layout.wrist)


def test_loader_batches_are_identical_with_the_cache(config, tmp_path):
    plain = make_loader(config)
    cached = make_loader(dataclasses.replace(config, frame_cache=str(tmp_path / "cache")))  # built here
    assert (tmp_path / "cache" / "index.json").is_file()
    it_p, it_c = iter(plain), iter(cached)
    for _ in range(3):
        a, b = next(it_p), next(it_c)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # resume states are interchangeable: the data source is the same dataset either way
    assert it_p.get_state() == it_c.get_state()


def test_a_stale_or_missing_cache_is_refused(config, tmp_path):
    episodes = open_episodes(config)
    with pytest.raises(FileNotFoundError, match="no frame cache"):
        FrameCache.open(tmp_path / "nothing", episodes)
    FrameCache.build(episodes, tmp_path / "cache", threads=1, progress=False)
    e = int(episodes.episodes("train")[0])
    video = episodes.episode(e)["files"].videos[episodes.layout.wrist][0]
    st = os.stat(video)
    os.utime(video, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # the dataset was rewritten
    with pytest.raises(ValueError, match="another state of the dataset"):
        FrameCache.open(tmp_path / "cache", episodes)


def test_trainers_starting_together_build_the_cache_once(config, tmp_path, monkeypatch):
    """ensure() under its lock: concurrent callers (threads here, processes in use) build once, all open it."""
    import threading

    episodes = open_episodes(config)
    builds, real_build = [], FrameCache.build.__func__
    start = threading.Barrier(3)

    def counting_build(cls, *a, **k):
        builds.append(threading.get_ident())
        return real_build(cls, *a, **k)

    monkeypatch.setattr(FrameCache, "build", classmethod(counting_build))
    caches = []

    def trainer():
        start.wait()
        caches.append(FrameCache.ensure(episodes, tmp_path / "cache", threads=1, progress=False))

    threads = [threading.Thread(target=trainer) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(builds) == 1 and len(caches) == 3
    e = int(sorted(episodes.episodes("train"))[0])
    for c in caches:
        np.testing.assert_array_equal(c.frame(e, 1, episodes.layout.wrist), episodes.frame(e, 1, episodes.layout.wrist))
