"""Training masks: the rendered source masks are the rasterizer's, augmentation only touches
what it should, and the patch masks reach the model through the jitted train step."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloak_jax import augment, raster, robots
from cloak_jax.letterbox import letterbox_band, letterbox_intrinsics
from cloak_jax.model import Batch
from cloak_jax.train import MaskPipeline, get_config, init_state, make_optimizer, make_train_step
from cloak_jax.train.step import STEP_KEYS, model_batch

from .conftest import take


@functools.lru_cache
def pipeline(variant):
    return MaskPipeline(get_config(f"debug_{variant}"))


def from_source(variant, train):
    """The variant's augmentation of given source masks, jitted (no rendering to compile)."""
    p = pipeline(variant)
    return jax.jit(lambda k, w, m, g: p.from_source(k, w, m, g, train=train))


REF_CHUNK = 4  # the `toy` fixture paints 4 frames per rasterizer call: the same compiled shape


def reference_masks(batch, dilate_px):
    """The rasterizer called directly, at intrinsics letterboxed by hand, cut to the band
    (REF_CHUNK frames per call: each image's mask does not depend on the batch it is drawn in,
    tests/test_raster.py::test_batched_equals_single_and_one_trace)."""
    emb = robots.load("franka_robotiq")
    K = letterbox_intrinsics(emb.wrist_camera.K(180, 320), 180, 320, 224, 224)
    q = np.asarray(emb.qpos(batch["qpos_src"][:, :7], batch["qpos_src"][:, 7]))
    T = np.asarray(batch["T_ee_cam"])
    assert len(q) % REF_CHUNK == 0, len(q)
    m = np.concatenate([np.asarray(raster.render_mask(emb, q[i:i + REF_CHUNK], T[i:i + REF_CHUNK], K, 224, 224,
                                                      dilate_px)) for i in range(0, len(q), REF_CHUNK)])
    return m & np.asarray(letterbox_band(180, 320, 224, 224))


@functools.lru_cache
def full_pipeline():
    """The cloak pipeline with rendering, jitted once: (train, validation) outputs."""
    p = pipeline("cloak")
    return jax.jit(lambda k, w, q, T: (p(k, w, q, T, train=True), p(k, w, q, T, train=False)))


def test_cloak_source_masks_are_the_rasterizers(toy):
    """The whole pipeline, jitted (render inside): train and validation outputs of one batch."""
    b = take(toy, [0, 5, 9, 20])
    tr, ev = full_pipeline()(jax.random.key(0), b["wrist"], b["qpos_src"], b["T_ee_cam"])
    ref = reference_masks(b, get_config("debug_cloak").mask_dilate_px)
    assert ref.any(axis=(1, 2)).all(), "every toy frame shows the gripper"
    for out in (tr, ev):
        np.testing.assert_array_equal(np.asarray(out.source_mask), ref)
        np.testing.assert_array_equal(np.asarray(out.patch_mask),  # padding rows out of the vote
                                      np.asarray(augment.patch_mask(out.mask, 14, pad_rows=(49, 49))))
    # training: roll-fill only inside the source mask, and the mask was augmented
    outside = ~ref[..., None]
    np.testing.assert_array_equal(np.where(outside, np.asarray(tr.wrist), 0), np.where(outside, b["wrist"], 0))
    assert (np.asarray(tr.mask) != ref).any() and not np.array_equal(np.asarray(tr.wrist), b["wrist"])
    # validation: construction only, as at deployment
    np.testing.assert_array_equal(np.asarray(ev.mask), ref)
    np.testing.assert_array_equal(np.asarray(ev.wrist), b["wrist"])


def test_cloak_augmentation_is_the_augment_kernel_with_per_sample_keys(toy):
    b = take(toy, [1, 2, 3, 4])
    key = jax.random.key(3)
    ref = reference_masks(b, get_config("debug_cloak").mask_dilate_px)
    f = from_source("cloak", True)
    out = f(key, b["wrist"], ref, b["qpos_src"][:, 7])
    # the kernel on the image band alone (rows 49-174), pasted back: fill from the scene, not the padding
    img, mask = augment.augment_batch(jax.random.split(key, 4), jnp.asarray(b["wrist"][:, 49:175]),
                                      jnp.asarray(ref[:, 49:175]))
    want_img, want_mask = b["wrist"].copy(), np.zeros_like(ref)
    want_img[:, 49:175], want_mask[:, 49:175] = np.asarray(img), np.asarray(mask)
    band = np.asarray(letterbox_band(180, 320, 224, 224))
    np.testing.assert_array_equal(np.asarray(out.mask), want_mask)
    assert not np.asarray(out.mask)[:, ~band.any(1)].any()  # padding never masked
    np.testing.assert_array_equal(np.asarray(out.wrist), want_img)
    np.testing.assert_array_equal(np.asarray(out.wrist)[:, ~band.any(1)], b["wrist"][:, ~band.any(1)])
    filled = np.asarray(out.wrist)[ref & (b["wrist"].max(-1) > 0)]
    assert (filled.max(-1) > 0).mean() > 0.9  # the body filled with scene: hardly any black padding pixel
    other = f(jax.random.key(4), b["wrist"], ref, b["qpos_src"][:, 7])
    assert (np.asarray(other.mask) != np.asarray(out.mask)).any(), "different keys, different augmentations"


def test_noaug_and_nomask(toy):
    b = take(toy, [0, 6, 12, 18])
    ref = reference_masks(b, get_config("debug_noaug").mask_dilate_px)
    out = from_source("noaug", True)(jax.random.key(0), b["wrist"], ref, b["qpos_src"][:, 7])
    np.testing.assert_array_equal(np.asarray(out.mask), ref)  # the bare source mask
    changed = np.asarray(out.wrist) != b["wrist"]
    assert changed.any() and not (changed & ~ref[..., None]).any()  # roll-filled inside M only
    none = from_source("nomask", True)(jax.random.key(0), b["wrist"], ref, b["qpos_src"][:, 7])
    assert not np.asarray(none.patch_mask).any() and np.array_equal(np.asarray(none.wrist), b["wrist"])


def test_overlap_masks_contain_one_known_target(toy):
    """debug_overlap knows two targets (UMI, YAM): every sample gets M u T_i(g) of one target i,
    over the batch both are drawn; training removes disks from it and adds nothing."""
    try:
        robots.load("yam")
    except robots.MissingAssetWheel:
        pytest.skip('debug_overlap\'s known targets include the YAM, whose assets need the yam extra: '
                    'pip install -e ".[yam]"')
    p = pipeline("overlap")
    assert get_config("debug_overlap").overlap_targets == ("franka_umi", "yam")
    b = take(toy, [2, 7, 15, 23] * 3)
    g = b["qpos_src"][:, 7]
    per = np.stack([np.stack([np.asarray(augment.target_mask(jnp.asarray(p.target_sdfs[i]), gg)) for gg in g])
                    for i in range(2)])  # [target, b, h, w]
    assert per.any(axis=(2, 3)).all() and (per[0] != per[1]).any()
    ref = reference_masks(b, get_config("debug_overlap").mask_dilate_px)
    got = np.asarray(from_source("overlap", False)(jax.random.key(1), b["wrist"], ref, g).mask)
    which = np.asarray([[np.array_equal(got[j], ref[j] | per[i, j]) for i in range(2)] for j in range(len(g))])
    assert which.any(axis=1).all()  # each sample: the source and one target
    assert (which[:, 0] & ~which[:, 1]).any() and (which[:, 1] & ~which[:, 0]).any()  # both drawn
    union = ref | per.any(axis=0)
    tr = np.asarray(from_source("overlap", True)(jax.random.key(0), b["wrist"], ref, g).mask)
    assert not (tr & ~union).any()  # training: (M u T_i(g)) minus disks, never more
    assert (tr != got).any()


def test_patch_masks_reach_the_model_through_the_jitted_step(toy):
    """The step's loss equals the model's loss on the pipeline's masked batch, not the unmasked one.

    The same compiled step also checks the schedule's first step (tests/train/test_schedule.py
    checks the schedule itself): its lr is warmup's non-zero first value and it moves the params
    by that much. One debug train step costs a few minutes of compile on the 2-core machine, so
    both properties share this one."""
    cfg = get_config("debug_cloak")
    mcfg = cfg.model_config()
    tx = make_optimizer(cfg)
    graphdef, state = init_state(cfg, mcfg, tx)
    # break the zero-init gates: every path live (the params only: the optimizer's moments stay
    # zero, as at a real first step)
    state = state.replace(params=jax.tree.map(
        lambda x: x + 0.05 * jnp.sin(jnp.arange(x.size).reshape(x.shape)) if x.dtype == jnp.float32 else x,
        state.params))
    b = take(toy, [0, 3, 8, 16])
    batch = {k: jnp.asarray(b[k]) for k in STEP_KEYS}
    # the step's keys, as documented in cloak_jax.train.step: fold_in(train key, step) -> (noise, mask, image)
    k_noise, k_mask, k_image = jax.random.split(jax.random.fold_in(state.rng, state.step), 3)
    wm = full_pipeline()(k_mask, batch["wrist"], batch["qpos_src"], batch["T_ee_cam"])[0]
    assert np.asarray(wm.patch_mask).any()
    assert cfg.image_augment
    mb = model_batch(mcfg, batch, wm, k_image)  # with openpi's image augmentation
    plain = model_batch(mcfg, batch, wm)
    for c in ("wrist", "exterior"):
        assert not np.allclose(np.asarray(mb.observation.images[c]), np.asarray(plain.observation.images[c]))
    unmasked = Batch(observation=mb.observation.replace(
        patch_masks={c: jnp.zeros_like(m) for c, m in mb.observation.patch_masks.items()}), actions=mb.actions)
    from flax import nnx

    loss = jax.jit(lambda p, k, x: nnx.merge(graphdef, p).compute_loss(k, x))
    want, without = float(loss(state.params, k_noise, mb)), float(loss(state.params, k_noise, unmasked))
    step = make_train_step(cfg, mcfg, graphdef, tx, pipeline("cloak"))
    state1, metrics = step(jax.tree.map(jnp.copy, state), batch)
    # the first step: lr = openpi's peak / (warmup_steps + 1), not 0, and the params move by it
    # (Adam's first update of a coordinate is lr * g / |g| (+ lr * weight_decay * p): the largest is lr0)
    lr0 = cfg.learning_rate / (cfg.warmup_steps + 1)
    assert float(metrics["lr"]) == pytest.approx(lr0, rel=1e-6)
    moved = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                for a, b in zip(jax.tree.leaves(state1.params), jax.tree.leaves(state.params)))
    assert moved == pytest.approx(lr0, rel=1e-2)
    with jax.transfer_guard("disallow"):  # no hidden host<->device transfer inside the step
        state2, _ = step(state1, batch)
    assert step._cache_size() == 1, "the step traced once for two calls"
    assert int(state2.step) == 2
    assert float(metrics["loss"]) == pytest.approx(want, rel=1e-6)
    assert abs(want - without) > 1e-4, "masking must change the loss for this test to mean anything"
    assert float(metrics["mask_frac"]) == pytest.approx(float(np.mean(np.asarray(wm.patch_mask))))
