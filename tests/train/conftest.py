"""Shared fixtures for the training tests: a persistent XLA compilation cache and toy frames.

Several tests build the same jitted train step in fresh `train()` calls (that is the point of a
kill-and-resume test); the on-disk compilation cache makes the second and later builds load
the executable instead of recompiling it. It is switched on for these tests only.
"""

from __future__ import annotations

import jax
import pytest

from cloak_jax.train.source import ArrayIterator, toy_frames


@pytest.fixture(scope="session", autouse=True)
def compilation_cache(tmp_path_factory):
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    saved = {n: getattr(jax.config, n) for n in names}
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("xla_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield
    for n, v in saved.items():
        jax.config.update(n, v)


@pytest.fixture(scope="session")
def toy():
    """3 toy episodes x 8 frames (gripper painted by the rasterizer), debug-model token budget.

    Painted 4 frames at a time with the debug configs' dilation, so the rasterizer compiles
    the one shape the tests' reference renders use.
    """
    return toy_frames(3, 8, max_token_len=96, seed=0, dilate_px=2, chunk=4)


def take(frames, idx):
    return {k: v[idx] for k, v in frames.items()}


def iterator(frames, batch_size=4, seed=0):
    return ArrayIterator(frames, batch_size, seed=seed)
