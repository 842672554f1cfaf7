"""Masks of the Cloak-VLA-Overlap baseline (paper supplement, "Baseline Details").

Overlap replaces the capsule stage by the TARGET embodiment's mask: M' = M u T(g), then the
same disk removal, and the same roll-fill of the source body pixels M. T(g) is "linearly
interpolated between open and closed positions of each target embodiment, conditioned on the
gripper position" g.

!! Gripper convention: g = 0 is OPEN, g = 1 is CLOSED (DROID's gripper_position). !!

What "interpolated" means here. The paper interpolates the target's configuration (open and
closed joint positions) and renders that. In image space we interpolate the signed distance
fields (SDF) of K >= 2 keyframe masks rendered at g = 0, 1/(K-1), ..., 1:

    T(g) = { p : (1 - t) sdf_i(p) + t sdf_{i+1}(p) < 0 },  g (K - 1) = i + t, 0 <= t <= 1,

with sdf < 0 inside. T(g) equals the keyframe masks exactly at their g and morphs continuously
between them: the edge moves by at most the SDF change, so there is no jump. The alternatives
are worse: a union of open and closed masks masks both poses at every g (more scene lost than
any real pose), and a pixelwise blend thresholded at 1/2 is a step from open to closed at
g = 1/2. Caveat: between two keyframes that are far apart relative to the jaw's width, an SDF
blend thins a moving jaw rather than sliding it; K = 2 (just open and closed) is the issue's
interface, and rendering a few intermediate keyframes with the rasterizer (K ~ 5-11, adjacent
keyframes overlapping) makes T(g) track the rendered pose closely.

The SDFs are computed once per target embodiment on the host (`mask_sdfs`, cv2's exact
Euclidean distance transform), since the paper precomputes the target masks offline; the
jitted kernels only blend and threshold.
"""

from __future__ import annotations

import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Num, PRNGKeyArray

from cloak_jax.augment import checks
from cloak_jax.augment.config import AugmentConfig, AugmentParams
from cloak_jax.augment.kernels import _sample, apply


def mask_sdf(mask: np.ndarray) -> np.ndarray:
    """Signed distance [H, W] float32 in px from each pixel center to the edge of `mask`.

    Negative inside, positive outside. The edge lies midway between a pixel of the mask and its
    nearest pixel outside: sdf = -(d_in - 1/2) inside and d_out - 1/2 outside, where d_in/d_out
    is the Euclidean distance to the nearest pixel center of the other set, so |sdf| >= 1/2 and
    `mask_sdf(m) < 0` recovers m exactly. An empty (full) mask gives +(H + W) (-(H + W))
    everywhere, farther than any pixel.
    """
    checks.check_mask(mask, "mask")
    m = np.asarray(mask)
    far = float(sum(m.shape))
    if not m.any():
        return np.full(m.shape, far, np.float32)
    if m.all():
        return np.full(m.shape, -far, np.float32)
    # distanceTransform: for each nonzero pixel, distance to the nearest zero pixel (exact L2).
    d_out = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_in = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(m, 0.5 - d_in, d_out - 0.5).astype(np.float32)


def mask_sdfs(keyframe_masks: np.ndarray) -> np.ndarray:
    """`mask_sdf` of each of K >= 2 keyframe masks [K, H, W] bool (g = 0 open ... g = 1 closed)."""
    checks.check_mask(keyframe_masks, "keyframe_masks", batched=True)
    if keyframe_masks.shape[0] < 2:
        raise ValueError(f"need K >= 2 keyframe masks (open ... closed), got {keyframe_masks.shape[0]}")
    return np.stack([mask_sdf(m) for m in np.asarray(keyframe_masks)])


def target_mask(sdfs: Float[Array, "k h w"], gripper: Float[Array, ""]) -> Bool[Array, "h w"]:
    """Target mask T(g) at gripper state g in [0, 1] (0 = open), from keyframe SDFs [K, H, W].

    A concrete g outside [0, 1] is an error; a traced g (under jit) is clipped. Piecewise-linear SDF blend between the two bracketing keyframes,
    thresholded at 0 (module docstring).
    """
    if sdfs.ndim != 3 or sdfs.shape[0] < 2:
        raise ValueError(f"sdfs must be [K, H, W] with K >= 2 (from mask_sdfs), got {sdfs.shape}")
    if not isinstance(gripper, jax.core.Tracer):  # a concrete value can be checked on the host
        g = np.asarray(gripper)
        if not (np.isfinite(g).all() and ((g >= 0) & (g <= 1)).all()):
            raise ValueError(f"gripper must be in [0, 1] (0 = open, 1 = closed), got {g}")
    k = sdfs.shape[0]
    x = jnp.clip(jnp.asarray(gripper, jnp.float32), 0.0, 1.0) * (k - 1)
    i = jnp.minimum(jnp.floor(x).astype(jnp.int32), k - 2)  # bracketing keyframes i, i + 1
    t = x - i
    sdf = (1.0 - t) * sdfs[i] + t * sdfs[i + 1]
    return sdf < 0


def overlap_sample_params(
    key: PRNGKeyArray,
    mask: Bool[Array, "h w"],
    target: Bool[Array, "h w"],
    config: AugmentConfig = AugmentConfig(),
) -> AugmentParams:
    """Draw one Overlap augmentation: roll offsets, no capsules, disks centered in M u target."""
    checks.check_mask(mask)
    checks.check_mask(target, "target")
    checks.check_config(config)
    if target.shape != mask.shape:
        raise ValueError(f"target {target.shape} and mask {mask.shape} disagree")
    return _sample(key, mask, config, use_capsules=False, target_mask=target)


def overlap_augment(
    key: PRNGKeyArray,
    image: Num[Array, "h w c"],
    mask: Bool[Array, "h w"],
    target: Bool[Array, "h w"],
    config: AugmentConfig = AugmentConfig(),
) -> tuple[Num[Array, "h w c"], Bool[Array, "h w"]]:
    """Overlap baseline for one example: I~ roll-filled on M, M~ = (M u target) minus disks.

    target: the target embodiment's mask, e.g. `target_mask(sdfs, gripper)`.
    """
    checks.check_image_mask(image, mask)
    return apply(overlap_sample_params(key, mask, target, config), image, mask, target)


@functools.partial(jax.jit, static_argnames="config")
def overlap_augment_batch(
    keys: PRNGKeyArray,
    images: Num[Array, "b h w c"],
    masks: Bool[Array, "b h w"],
    sdfs: Float[Array, "k h w"],
    grippers: Float[Array, "b"],
    config: AugmentConfig = AugmentConfig(),
) -> tuple[Num[Array, "b h w c"], Bool[Array, "b h w"]]:
    """Overlap baseline over a batch, jitted: one target embodiment (keyframe SDFs shared),
    one gripper state per example (0 = open)."""
    checks.check_image_mask(images, masks, batched=True)
    checks.check_batch(keys, images.shape[0])
    if sdfs.ndim != 3 or sdfs.shape[1:] != masks.shape[1:]:
        raise ValueError(f"sdfs must be [K, H, W] with the masks' H, W {masks.shape[1:]}, got {sdfs.shape}")
    if grippers.shape != (images.shape[0],):
        raise ValueError(f"need one gripper state per example: grippers {grippers.shape}, batch {images.shape[0]}")

    def one(key, image, mask, g):
        return overlap_augment(key, image, mask, target_mask(sdfs, g), config)

    return jax.vmap(one)(keys, images, masks, grippers)
