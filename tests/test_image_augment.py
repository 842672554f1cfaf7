"""openpi's image augmentation (`cloak_jax.augment.image`) against cv2's resize and rotation,
and the properties the wrist camera relies on (no geometric change, per-sample draws)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloak_jax.augment import ImageAugmentConfig, augment_images
from cloak_jax.augment.image import color_jitter, crop_rotate, resample_crop_rotate

H, W = 60, 80


@pytest.fixture(scope="module")
def img():
    return np.random.default_rng(0).random((H, W, 3)).astype(np.float32)


def test_identity_parameters_return_the_image(img):
    np.testing.assert_allclose(np.asarray(resample_crop_rotate(jnp.asarray(img), 0, 0, (H, W), 0.0)), img, atol=1e-6)
    out = color_jitter(jax.random.key(0), jnp.asarray(img), 0.0, 0.0, 0.0)
    np.testing.assert_allclose(np.asarray(out), img, atol=1e-6)


def test_crop_resize_is_cv2s_resize_of_the_crop(img):
    oy, ox, ch, cw = 2, 3, 57, 76
    ref = cv2.resize(img[oy:oy + ch, ox:ox + cw], (W, H), interpolation=cv2.INTER_LINEAR)
    got = np.asarray(resample_crop_rotate(jnp.asarray(img), oy, ox, (ch, cw), 0.0))
    np.testing.assert_allclose(got[1:-1, 1:-1], ref[1:-1, 1:-1], atol=1e-4)  # edges: see the docstring


@pytest.mark.parametrize("deg", [4.0, -3.0])
def test_rotation_is_cv2s_counter_clockwise_rotation(img, deg):
    M = cv2.getRotationMatrix2D(((W - 1) / 2, (H - 1) / 2), deg, 1.0)
    ref = cv2.warpAffine(img, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    got = np.asarray(resample_crop_rotate(jnp.asarray(img), 0, 0, (H, W), deg))
    np.testing.assert_allclose(got[5:-5, 5:-5], ref[5:-5, 5:-5], atol=1e-4)


def test_random_crop_rotate_stays_in_openpis_ranges(img):
    """A drawn transform is one of the family: the output equals resample_crop_rotate at some
    offset and angle within range (found by search over the offsets, angle refit)."""
    out = np.asarray(crop_rotate(jax.random.key(3), jnp.asarray(img), 0.95, 5.0))
    ch, cw = int(H * 0.95), int(W * 0.95)
    oy, ox, d = (a.ravel() for a in np.meshgrid(np.arange(H - ch + 1), np.arange(W - cw + 1),
                                                 np.linspace(-5, 5, 81), indexing="ij"))
    fam = jax.jit(jax.vmap(lambda a, b, c: resample_crop_rotate(jnp.asarray(img), a, b, (ch, cw), c)))(oy, ox, d)
    err = np.abs(np.asarray(fam) - out).mean(axis=(1, 2, 3))
    assert err.min() < 0.02 < np.median(err)  # one member of the family (to the 1/8 deg grid), not any
    assert not np.allclose(out, img, atol=1e-3)


def test_color_jitter_factors(img):
    x = jnp.asarray(img) * 0.5 + 0.25  # away from the clip
    b = np.asarray(color_jitter(jax.random.key(1), x, 0.3, 0.0, 0.0)) / np.asarray(x)
    assert np.ptp(b) < 1e-5 and 0.7 <= b.mean() <= 1.3  # brightness: one factor in range
    grey = jnp.broadcast_to(x[..., :1], x.shape)
    np.testing.assert_allclose(np.asarray(color_jitter(jax.random.key(2), grey, 0.0, 0.0, 0.5)), grey, atol=1e-6)
    c = np.asarray(color_jitter(jax.random.key(4), x, 0.0, 0.4, 0.0))
    luma = np.asarray([0.299, 0.587, 0.114], np.float32)
    assert float((c @ luma).mean()) == pytest.approx(float((np.asarray(x) @ luma).mean()), abs=1e-5)  # about mean grey
    assert np.all((c >= 0) & (c <= 1))


def test_batch_wrist_keeps_geometry_exterior_moves_and_samples_differ():
    rng = np.random.default_rng(1)
    base = np.full((4, 32, 32, 3), -0.5, np.float32)
    base[:, 10:14, 20:24] = 0.8  # a bright square
    base += rng.normal(0, 0.01, base.shape).astype(np.float32)
    x = jnp.asarray(base)
    out = jax.jit(lambda k, i: augment_images(k, i))(jax.random.key(0), {"wrist": x, "exterior": x})
    w, e = np.asarray(out["wrist"]), np.asarray(out["exterior"])
    bright = base.mean(-1) > 0
    for i in range(4):  # the wrist: colour only, the square stays where it was (its mask stays aligned)
        wi = w[i].mean(-1)
        assert wi[bright[i]].min() > wi[~bright[i]].max()
    assert not np.allclose(w[0], w[1])  # independent draws per sample
    moved = [(e[i].mean(-1) > e[i].mean()).astype(bool) != bright[i] for i in range(4)]
    assert any(m.sum() > 2 for m in moved)  # the exterior is cropped / rotated
    with pytest.raises(ValueError, match=r"\[b, h, w, 3\]"):
        augment_images(jax.random.key(0), {"wrist": x[..., :2]})
    with pytest.raises(ValueError, match="crop"):
        ImageAugmentConfig(crop=0.0)
