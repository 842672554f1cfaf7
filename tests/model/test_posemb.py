"""The ViT's fixed 2D sine-cosine position embeddings (`ViTConfig.posemb = "sincos2d"`)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cloak_jax import runs
from cloak_jax.model import ViTConfig, get_config
from cloak_jax.model.vit import ViT, posemb_sincos2d
from cloak_jax.train import TrainConfig


def _reference(grid: int, width: int, temperature: float = 10_000.0) -> np.ndarray:
    """Patch by patch, in float64: [sin(c w_k), cos(c w_k), sin(r w_k), cos(r w_k)] over k."""
    n = width // 4
    w = [temperature ** (-k / (n - 1)) for k in range(n)]
    rows = []
    for r in range(grid):
        for c in range(grid):
            rows.append([math.sin(c * x) for x in w] + [math.cos(c * x) for x in w]
                        + [math.sin(r * x) for x in w] + [math.cos(r * x) for x in w])
    return np.asarray(rows)[None]


@pytest.mark.parametrize("grid,width", [(16, 32), (4, 8), (16, 192)])
def test_sincos2d_matches_the_formula(grid, width):
    pe = np.asarray(posemb_sincos2d(grid, width))
    assert pe.shape == (1, grid * grid, width)
    np.testing.assert_allclose(pe, _reference(grid, width), atol=2e-5)
    # patch (0, 0): every sine 0, every cosine 1; each code has norm sqrt(width / 2)
    np.testing.assert_allclose(pe[0, 0], np.r_[np.zeros(width // 4), np.ones(width // 4)].tolist() * 2, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(pe[0], axis=1), math.sqrt(width / 2), rtol=1e-5)


def test_sincos2d_codes_are_distinct_and_nearby_patches_are_near():
    grid, width = 16, 32
    pe = np.asarray(posemb_sincos2d(grid, width))[0].reshape(grid, grid, width)
    flat = pe.reshape(-1, width)
    d = np.linalg.norm(flat[:, None] - flat[None], axis=-1)
    assert d[~np.eye(len(flat), dtype=bool)].min() > 1e-3  # no two patches share a code
    # one step along a row or a column is nearer than eight steps, from every patch
    assert np.all(np.linalg.norm(pe[:, 1:9] - pe[:, :8], axis=-1) < np.linalg.norm(pe[:, 8:16] - pe[:, :8], axis=-1))
    assert np.all(np.linalg.norm(pe[1:9] - pe[:8], axis=-1) < np.linalg.norm(pe[8:16] - pe[:8], axis=-1))


def test_vit_with_sincos2d_has_no_posemb_param_and_still_ignores_masked_pixels():
    cfg = ViTConfig(width=32, depth=2, mlp_dim=64, num_heads=2, posemb="sincos2d")
    learn = nnx.state(ViT(dataclasses.replace(cfg, posemb="learn"), 16, dtype=jnp.float32, remat=False,
                          rngs=nnx.Rngs(0)), nnx.Param)
    vit = ViT(cfg, 16, dtype=jnp.float32, remat=False, rngs=nnx.Rngs(0))
    fixed = nnx.state(vit, nnx.Param)
    assert "pos_embedding" in learn and "pos_embedding" not in fixed
    size = lambda s: sum(x.size for x in jax.tree.leaves(s))  # noqa: E731
    assert size(learn) - size(fixed) == cfg.num_patches * cfg.width

    rs = np.random.default_rng(0)
    images = jnp.asarray(rs.uniform(-1, 1, (2, 224, 224, 3)), jnp.float32)
    mask = jnp.asarray(rs.uniform(size=(2, cfg.num_patches)) < 0.3)
    out0 = vit(images, mask)
    pm = np.repeat(np.repeat(np.asarray(mask).reshape(2, cfg.grid, cfg.grid), 14, 1), 14, 2)
    noisy = np.asarray(images).copy()
    noisy[pm] = rs.uniform(-5, 5, noisy[pm].shape)
    out1 = vit(jnp.asarray(noisy), mask)
    keep = ~np.asarray(mask)
    np.testing.assert_array_equal(np.asarray(out1)[keep], np.asarray(out0)[keep])
    # the embedding is in the tokens: the same image shifted by one patch gives other tokens
    shifted = jnp.roll(images, 14, axis=2)
    assert np.abs(np.asarray(vit(shifted, None))[:, 1] - np.asarray(vit(images, None))[:, 0]).max() > 1e-3


def test_train_config_vit_posemb_override_and_errors():
    cfg = TrainConfig(model="debug", vit_posemb="sincos2d")
    assert runs.model_config(cfg).vit.posemb == "sincos2d"
    assert runs.model_config(TrainConfig(model="debug")).vit.posemb == get_config("debug").vit.posemb == "learn"
    assert runs.RunSpec.of(cfg).vit_posemb == "sincos2d"
    with pytest.raises(ValueError, match="vit_posemb must be one of"):
        TrainConfig(vit_posemb="sincos")
    with pytest.raises(ValueError, match="learned ViT position embeddings"):
        TrainConfig(model="pi05", vit_posemb="sincos2d", init_weights="/some/openpi/params", tokenizer="x.model")
    with pytest.raises(ValueError, match="posemb must be one of"):
        ViTConfig(width=32, depth=1, mlp_dim=8, num_heads=2, posemb="rope")
    with pytest.raises(ValueError, match="divisible by 4"):
        ViTConfig(width=30, depth=1, mlp_dim=8, num_heads=2, posemb="sincos2d")
