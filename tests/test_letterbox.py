"""cloak_jax.letterbox: openpi parity for images, any-coverage for masks, and agreement with
rendering a mask straight into the letterboxed frame."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cloak_jax import raster
from cloak_jax.letterbox import (letterbox, letterbox_band, letterbox_geometry,
                                 letterbox_intrinsics)

SRC_H, SRC_W, DST = 180, 320, 224  # DROID wrist image -> model input
K_SRC = np.array([[175.0, 0.0, 162.0], [0.0, 175.0, 90.0], [0.0, 0.0, 1.0]])  # ZED-Mini-like


def test_droid_geometry():
    g = letterbox_geometry(SRC_H, SRC_W, DST, DST)
    assert g.resized_hw == (126, 224) and (g.pad_top, g.pad_left) == (49, 0)
    assert g.scale_yx == pytest.approx((0.7, 0.7))
    band = np.asarray(letterbox_band(SRC_H, SRC_W, DST, DST))
    assert band.sum() == 126 * 224 and band[49:175].all() and not band[:49].any()


def test_image_matches_openpi_resize_with_pad():
    """openpi's recipe, written out: jax.image.resize to int(size / ratio), round, pad 0."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, SRC_H, SRC_W, 3), dtype=np.uint8)
    out = np.asarray(jax.jit(letterbox, static_argnums=(1, 2))(img, DST, DST))
    resized = jax.image.resize(img.astype(np.float32), (2, 126, 224, 3), method="linear")
    want = np.zeros((2, DST, DST, 3), np.uint8)
    want[:, 49:175] = np.asarray(jnp.round(resized).clip(0, 255).astype(jnp.uint8))
    np.testing.assert_array_equal(out, want)
    f = letterbox(img.astype(np.float32) / 127.5 - 1.0, DST, DST)
    assert f.dtype == jnp.float32 and float(f[0, 0, 0, 0]) == -1.0  # float pad: -1


def test_mask_is_exactly_the_influence_region():
    """Masked letterboxed pixels are exactly those whose image value depends on masked pixels."""
    rng = np.random.default_rng(1)
    mask = np.zeros((SRC_H, SRC_W), bool)
    mask[60:110, 100:180] = True
    mask[rng.integers(0, SRC_H, 30), rng.integers(0, SRC_W, 30)] = True  # isolated pixels
    img = rng.random((SRC_H, SRC_W, 1)).astype(np.float32) * 2 - 1
    bumped = np.where(mask[..., None], img + 0.5, img).astype(np.float32)
    a = np.asarray(jax.image.resize(img, (126, 224, 1), "linear"))[..., 0]
    b = np.asarray(jax.image.resize(bumped, (126, 224, 1), "linear"))[..., 0]
    influenced = np.zeros((DST, DST), bool)
    influenced[49:175] = a != b
    lb = np.asarray(letterbox(mask, DST, DST))
    assert lb.dtype == bool and lb.shape == (DST, DST)
    np.testing.assert_array_equal(lb, influenced)


def test_batched_masks_and_bad_input():
    m = np.zeros((3, 2, SRC_H, SRC_W), bool)
    m[1, 0, 10:20, 10:20] = True
    out = np.asarray(letterbox(m, DST, DST))
    assert out.shape == (3, 2, DST, DST) and out[1, 0].any() and not out[0].any()
    with pytest.raises(ValueError, match="unsupported dtype"):
        letterbox(np.zeros((SRC_H, SRC_W, 3), np.int32), DST, DST)


def _gripper_like():
    """Two boxy fingers and a palm seen from a camera on the palm (camera body: 'hand')."""
    xml = """<mujoco><default><geom contype='0' conaffinity='0'/></default><worldbody>
      <body name='hand'><joint type='slide' axis='1 0 0'/>
        <geom type='box' size='0.03 0.01 0.01' pos='0 0 0.03' euler='0.2 0.1 0'/>
        <geom type='box' size='0.006 0.008 0.04' pos='0.03 0.01 0.08' euler='0 0.3 0'/>
        <geom type='box' size='0.006 0.008 0.04' pos='-0.03 0.01 0.08' euler='0 -0.3 0.2'/>
      </body></worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def test_direct_render_in_letterboxed_frame_agrees():
    """Rendering with letterboxed intrinsics lies inside letterbox(mask) and within 2 px of it.

    The direct render samples the exact silhouette at the letterboxed pixel centres; the
    letterboxed mask adds the resize filter's footprint (<= ~1.43 source px) around it.
    """
    m = _gripper_like()
    r = raster.MaskRenderer(m, [0, 1, 2], "hand", znear=0.005)
    T = np.eye(4)
    T[:3, 3] = [0.0, -0.035, 0.0]
    src = np.asarray(r(np.zeros(1), T, K_SRC, SRC_H, SRC_W))
    K_dst = np.asarray(letterbox_intrinsics(K_SRC, SRC_H, SRC_W, DST, DST))
    np.testing.assert_allclose(K_dst, [[122.5, 0, 113.25], [0, 122.5, 111.85], [0, 0, 1]],
                               atol=1e-9)
    direct = np.asarray(r(np.zeros(1), T, K_dst, DST, DST)) & np.asarray(
        letterbox_band(SRC_H, SRC_W, DST, DST))
    lb = np.asarray(letterbox(src, DST, DST))
    assert 0.02 < src.mean() < 0.6  # a real, partial mask
    assert not (direct & ~lb).any()
    assert not (lb & ~np.asarray(raster.dilate(jnp.asarray(direct), 2))).any()
    assert (lb & ~direct).sum() < 0.2 * direct.sum()
