"""Shared fixtures: the debug model, built and jitted once per test session."""

from __future__ import annotations

import types

import jax
import numpy as np
import pytest
from flax import nnx

from cloak_jax.model import get_config
from cloak_jax.model.vla import Pi05


def jitted_fns(graphdef):
    """(loss, sample) jitted on (state, rng, batch|observation): the split/merge jit boundary."""

    @jax.jit
    def loss(state, rng, batch):
        return nnx.merge(graphdef, state).compute_loss(rng, batch)

    @jax.jit
    def sample(state, rng, observation):
        return nnx.merge(graphdef, state).sample_actions(rng, observation)

    return loss, sample


def graphdef_of(cfg):
    """The graphdef of a config's model, without allocating or compiling."""
    return nnx.split(nnx.eval_shape(lambda: Pi05(cfg, rngs=nnx.Rngs(params=jax.random.key(0)))))[0]


def pixel_mask(patch_mask: np.ndarray, grid: int, patch: int) -> np.ndarray:
    """bool [b, p] patch mask -> bool [b, grid*patch, grid*patch] pixel mask (row-major patches)."""
    m = np.asarray(patch_mask).reshape(-1, grid, grid)
    return np.repeat(np.repeat(m, patch, axis=1), patch, axis=2)


def jitter(state, seed: int = 0, scale: float = 0.1):
    """Add N(0, scale^2) to every param. At init the adaRMSNorm Dense kernels (hence every gate)
    are zero, so the action expert ignores attention and the prefix entirely: an invariance test on
    the raw init would pass vacuously. Tests use this jittered state, where every path is live."""
    rs = np.random.default_rng(seed)  # numpy: no per-shape compile of a PRNG kernel
    return jax.tree.map(lambda x: x + scale * rs.standard_normal(x.shape).astype(x.dtype), state)


@pytest.fixture(scope="session")
def debug():
    """The debug model with a jittered (non-degenerate) state; see `jitter`."""
    cfg = get_config("debug")
    model = cfg.create(jax.random.key(0))
    graphdef, state = nnx.split(model)
    state = jitter(state)
    loss, sample = jitted_fns(graphdef)
    return types.SimpleNamespace(cfg=cfg, model=model, graphdef=graphdef, state=state, loss=loss, sample=sample)
