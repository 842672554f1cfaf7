"""Cloak's masking semantics on the jitted model: masked wrist patches are never read."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cloak_jax.model import attention, prefix_masks, token_positions

from .conftest import graphdef_of, jitted_fns, pixel_mask

RNG = jax.random.key(7)


def _replace_obs(batch, **kw):
    return dataclasses.replace(batch, observation=dataclasses.replace(batch.observation, **kw))


def _perturb(batch, cfg, which: str, seed: int = 1, scale: float = 5.0):
    """New pixels ~ U[-scale, scale] on the wrist's masked ('masked') or unmasked ('unmasked') patches."""
    obs = batch.observation
    pm = pixel_mask(obs.patch_masks["wrist"], cfg.vit.grid, cfg.vit.patch_size)
    sel = pm if which == "masked" else ~pm
    wrist = np.asarray(obs.images["wrist"]).copy()
    noise = np.random.default_rng(seed).uniform(-scale, scale, wrist.shape).astype(np.float32)
    wrist[sel] = noise[sel]
    return _replace_obs(batch, images={**obs.images, "wrist": jnp.asarray(wrist)})


def _set_wrist_mask(batch, mask):
    obs = batch.observation
    return _replace_obs(batch, patch_masks={**obs.patch_masks, "wrist": jnp.asarray(mask)})


@pytest.fixture(scope="module")
def batch(debug):
    b = debug.cfg.fake_batch(2, seed=0)
    assert 0 < int(b.observation.patch_masks["wrist"].sum()) < b.observation.patch_masks["wrist"].size
    return b


def test_attention_masked_keys_have_no_influence():
    rs = np.random.default_rng(0)
    b, t, s, n, k, h = 2, 5, 7, 4, 2, 8
    q, kk, v = (jnp.asarray(rs.standard_normal(x), jnp.float32) for x in ((b, t, n, h), (b, s, k, h), (b, s, k, h)))
    mask = jnp.asarray(rs.uniform(size=(b, t, s)) < 0.6).at[0, 0].set(False)  # row (0, 0): no key at all
    out = attention(q, kk, v, mask)
    kk2 = jnp.where(mask.any(1)[:, :, None, None], kk, 1e3 * kk)  # keys nobody reads
    v2 = jnp.where(mask.any(1)[:, :, None, None], v, -1e3)
    # Only keys unread by EVERY query changed: outputs must be bitwise equal.
    np.testing.assert_array_equal(attention(q, kk2, v2, mask), out)
    np.testing.assert_array_equal(out[0, 0], 0.0)  # fully masked row: zero, not a mean of masked values
    # Independent reference: per-head softmax over readable keys only.
    qr = np.asarray(q).reshape(b, t, k, n // k, h)
    logits = np.einsum("btkgh,bskh->bkgts", qr, np.asarray(kk))
    logits = np.where(np.asarray(mask)[:, None, None], logits, -np.inf)
    with np.errstate(invalid="ignore"):
        p = np.exp(logits - logits.max(-1, keepdims=True))
        p = np.nan_to_num(p / p.sum(-1, keepdims=True))
    ref = np.einsum("bkgts,bskh->btkgh", p, np.asarray(v)).reshape(b, t, n, h)
    np.testing.assert_allclose(out, ref, atol=1e-5)
    np.testing.assert_allclose(attention(q, kk, v, None), attention(q, kk, v, jnp.ones_like(mask)), atol=1e-6)


def test_vit_unmasked_tokens_ignore_masked_pixels(debug, batch):
    cfg = debug.cfg

    @jax.jit
    def vit(state, images, mask):
        return nnx.merge(debug.graphdef, state).img(images, mask)

    mask = batch.observation.patch_masks["wrist"]
    out0 = vit(debug.state, batch.observation.images["wrist"], mask)
    assert out0.shape == (2, cfg.vit.num_patches, cfg.llm.width)
    out1 = vit(debug.state, _perturb(batch, cfg, "masked").observation.images["wrist"], mask)
    keep = ~np.asarray(mask)
    np.testing.assert_array_equal(np.asarray(out1)[keep], np.asarray(out0)[keep])
    assert np.all(np.isfinite(out1))
    # and the test can fail: unmasked pixels do change unmasked tokens
    out2 = vit(debug.state, _perturb(batch, cfg, "unmasked").observation.images["wrist"], mask)
    assert np.abs(np.asarray(out2)[keep] - np.asarray(out0)[keep]).max() > 1e-3


def test_loss_and_actions_invariant_to_masked_pixels(debug, batch):
    loss0 = debug.loss(debug.state, RNG, batch)
    act0 = debug.sample(debug.state, RNG, batch.observation)
    pert = _perturb(batch, debug.cfg, "masked")
    loss1 = debug.loss(debug.state, RNG, pert)
    act1 = debug.sample(debug.state, RNG, pert.observation)
    assert np.isfinite(loss0) and np.all(np.isfinite(act0))
    assert abs(float(loss1) - float(loss0)) <= 1e-6 * max(1.0, abs(float(loss0)))
    np.testing.assert_allclose(act1, act0, rtol=0, atol=1e-6)
    # Control: the same change on unmasked wrist patches moves both.
    pert_u = _perturb(batch, debug.cfg, "unmasked")
    assert abs(float(debug.loss(debug.state, RNG, pert_u)) - float(loss0)) > 1e-5
    assert np.abs(debug.sample(debug.state, RNG, pert_u.observation) - act0).max() > 1e-5


def test_masking_changes_the_model_output(debug, batch):
    none = _set_wrist_mask(batch, np.zeros((2, debug.cfg.vit.num_patches), bool))
    assert abs(float(debug.loss(debug.state, RNG, none)) - float(debug.loss(debug.state, RNG, batch))) > 1e-6


def test_zero_mask_equals_unmasked_model(debug, batch):
    cfg_u = debug.cfg.replace(mask_patches=False)
    loss_u, sample_u = jitted_fns(graphdef_of(cfg_u))
    zero = _set_wrist_mask(batch, np.zeros((2, debug.cfg.vit.num_patches), bool))
    np.testing.assert_allclose(debug.loss(debug.state, RNG, zero), loss_u(debug.state, RNG, batch), rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        debug.sample(debug.state, RNG, zero.observation), sample_u(debug.state, RNG, batch.observation), rtol=0, atol=1e-6
    )
    # The unmasked model ignores patch masks entirely (it does read "masked" pixels).
    assert abs(float(loss_u(debug.state, RNG, _perturb(batch, debug.cfg, "masked"))) - float(loss_u(debug.state, RNG, batch))) > 1e-5


def test_all_ones_mask_is_finite_and_invariant(debug, batch):
    ones = _set_wrist_mask(batch, np.ones((2, debug.cfg.vit.num_patches), bool))
    loss, act = debug.loss(debug.state, RNG, ones), debug.sample(debug.state, RNG, ones.observation)
    assert np.isfinite(loss) and np.all(np.isfinite(act))
    pert = _perturb(ones, debug.cfg, "masked", scale=1e3)
    np.testing.assert_allclose(debug.loss(debug.state, RNG, pert), loss, rtol=0, atol=1e-6)
    np.testing.assert_allclose(debug.sample(debug.state, RNG, pert.observation), act, rtol=0, atol=1e-6)
    grads = jax.jit(jax.grad(lambda s: nnx.merge(debug.graphdef, s).compute_loss(RNG, ones)))(debug.state)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_rope_positions_ignore_patch_masks(debug, batch):
    cfg = debug.cfg
    n, l, H = cfg.vit.num_patches, cfg.max_token_len, cfg.action_horizon
    zero = _set_wrist_mask(batch, np.zeros((2, n), bool)).observation
    pre0, suf0 = token_positions(cfg, zero)
    pre1, suf1 = token_positions(cfg, batch.observation)
    np.testing.assert_array_equal(pre1, pre0)
    np.testing.assert_array_equal(suf1, suf0)
    # All cameras valid: prefix positions are 0..s-1 over valid slots; actions continue after the prompt.
    n_tok = np.asarray(batch.observation.token_mask).sum(1)
    np.testing.assert_array_equal(pre1[:, : 2 * n], np.broadcast_to(np.arange(2 * n), (2, 2 * n)))
    np.testing.assert_array_equal(suf1, (2 * n + n_tok)[:, None] + np.arange(H))
    assert pre1.shape == (2, 2 * n + l)
    # The naive openpi rule cumsum(readable) - 1 would shift them: the test can tell.
    _, readable = prefix_masks(cfg, batch.observation)
    assert not np.array_equal(np.cumsum(readable, 1) - 1, pre1)
    # Camera-level validity does move positions (an invalid camera takes no positions).
    obs = dataclasses.replace(
        batch.observation, image_masks={"exterior": jnp.array([True, False]), "wrist": jnp.array([True, True])}
    )
    _, suf2 = token_positions(cfg, obs)
    np.testing.assert_array_equal(suf2[1], suf1[1] - n)
    np.testing.assert_array_equal(suf2[0], suf1[0])


def test_exterior_patch_mask_is_ignored(debug, batch):
    ext = np.zeros((2, debug.cfg.vit.num_patches), bool)
    ext[:, :50] = True
    obs = batch.observation
    b2 = _replace_obs(batch, patch_masks={**obs.patch_masks, "exterior": jnp.asarray(ext)})
    np.testing.assert_array_equal(debug.loss(debug.state, RNG, b2), debug.loss(debug.state, RNG, batch))


def test_same_key_same_sample_different_key_different(debug, batch):
    a = debug.sample(debug.state, RNG, batch.observation)
    np.testing.assert_array_equal(debug.sample(debug.state, RNG, batch.observation), a)
    assert np.abs(debug.sample(debug.state, jax.random.key(8), batch.observation) - a).max() > 1e-4
    assert a.shape == (2, debug.cfg.action_horizon, debug.cfg.action_dim)


def test_cached_prefix_path_equals_joint_pass(debug, batch):
    """The prefix never reads the suffix: prefix KV cache + suffix pass == one joint pass."""
    cfg = debug.cfg
    x_t = jax.random.normal(jax.random.key(3), (2, cfg.action_horizon, cfg.action_dim))
    t = jnp.array([0.3, 0.9])

    @jax.jit
    def both(state):
        m = nnx.merge(debug.graphdef, state)
        return m.velocity(batch.observation, x_t, t), m.suffix_velocity(m.prefix_cache(batch.observation), x_t, t)

    joint, cached = both(debug.state)
    np.testing.assert_allclose(cached, joint, rtol=1e-5, atol=1e-5)
    # K noise draws sharing one prefix pass: finite and close to the mean of single draws' scale.
    loss_k = jax.jit(lambda s: nnx.merge(debug.graphdef, s).compute_loss(RNG, batch, num_noise=4))(debug.state)
    assert np.isfinite(loss_k)


def test_jitted_loss_traces_once(debug):
    traces = []

    @jax.jit
    def loss(state, rng, b):
        traces.append(1)
        return nnx.merge(debug.graphdef, state).compute_loss(rng, b)

    for seed in range(3):
        loss(debug.state, jax.random.key(seed), debug.cfg.fake_batch(2, seed=seed))
    assert len(traces) == 1


def test_invalid_camera_is_never_read(debug, batch):
    """Camera-level validity (image_masks False) removes the whole camera from the keys."""
    obs = batch.observation
    off = dict(exterior=jnp.array([False, False]), wrist=jnp.array([True, True]))
    b_off = _replace_obs(batch, image_masks=off)
    ext = jnp.asarray(np.random.default_rng(4).uniform(-1, 1, obs.images["exterior"].shape), jnp.float32)
    b_off2 = _replace_obs(b_off, images={**obs.images, "exterior": ext})
    np.testing.assert_allclose(debug.loss(debug.state, RNG, b_off2), debug.loss(debug.state, RNG, b_off), rtol=0, atol=1e-6)
    assert abs(float(debug.loss(debug.state, RNG, b_off)) - float(debug.loss(debug.state, RNG, batch))) > 1e-6
