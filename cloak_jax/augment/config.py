"""Augmentation hyperparameters (`AugmentConfig`) and the sampled parameters (`AugmentParams`).

Pixel units. Every length range in `AugmentConfig` is in pixels of a `reference_size` x
`reference_size` image (224 x 224, the pi0.5 ViT input, where the paper states them). For an
image of H x W pixels they are multiplied by

    scale = max(H, W) / reference_size

because openpi letterboxes every camera image to 224 x 224 with its long side filling the frame
(`resize_with_pad`): a length that is 16 px at 224 x 224 is 16 * max(H, W) / 224 px in the
H x W frame it came from. So augmenting DROID's 180 x 320 wrist frame before letterboxing
(scale 320/224) and augmenting its 126 x 224 letterboxed content (scale 1) give capsules and disks
of the same size in the image the ViT sees. (min(H, W) would shrink them by 180/320 on wide
images.) Roll offsets are fractions of H and W and need no scale.
"""

from __future__ import annotations

import dataclasses
import math

import jax
from jaxtyping import Array, Bool, Float, Int


def _check_range(name: str, lo: float, hi: float, *, min_lo: float | None = None) -> None:
    if not lo <= hi:
        raise ValueError(f"AugmentConfig.{name} must be (lo, hi) with lo <= hi, got ({lo}, {hi})")
    if min_lo is not None and lo < min_lo:
        raise ValueError(f"AugmentConfig.{name} lower bound must be >= {min_lo}, got {lo}")


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the three-stage mask augmentation (paper supplement, Algorithm 2).

    Defaults are the paper's values. All ranges are closed intervals (lo, hi); counts are
    integers drawn uniformly from {lo, ..., hi}. Hashable, so it can be a static jit argument.
    """

    # Image size (px) at which the *_px ranges below hold; scaled by max(H, W) / reference_size.
    reference_size: int = 224
    # Roll offset as a fraction of the image size: dh ~ U{ceil(H lo) .. floor(H hi)}, same for W.
    roll_frac: tuple[float, float] = (1 / 3, 2 / 3)
    # Number of capsules N+ ~ U{lo, ..., hi}; hi is the fixed number of capsule slots.
    n_capsules: tuple[int, int] = (1, 2)
    # Capsule radius r ~ U[12, 16] px (reference px).
    capsule_radius_px: tuple[float, float] = (12.0, 16.0)
    # Capsule length L ~ U[32, 64] px: length of the axis segment, caps excluded (reference px).
    capsule_length_px: tuple[float, float] = (32.0, 64.0)
    # Capsule tilt theta ~ U[-30, 30] deg from the vertical image axis.
    capsule_tilt_deg: tuple[float, float] = (-30.0, 30.0)
    # Number of disks N- ~ U{lo, ..., hi}; hi is the fixed number of disk slots.
    n_disks: tuple[int, int] = (1, 2)
    # Disk radius rho ~ U[8, 16] px (reference px).
    disk_radius_px: tuple[float, float] = (8.0, 16.0)

    def __post_init__(self):
        if not (isinstance(self.reference_size, int) and self.reference_size > 0):
            raise ValueError(f"AugmentConfig.reference_size must be a positive int, got {self.reference_size!r}")
        _check_range("roll_frac", *self.roll_frac, min_lo=0.0)
        if self.roll_frac[1] > 1.0:
            raise ValueError(f"AugmentConfig.roll_frac upper bound must be <= 1, got {self.roll_frac[1]}")
        for name in ("n_capsules", "n_disks"):
            lo, hi = getattr(self, name)
            if not (isinstance(lo, int) and isinstance(hi, int)):
                raise ValueError(f"AugmentConfig.{name} must be a pair of ints, got {(lo, hi)!r}")
            _check_range(name, lo, hi, min_lo=0)
        _check_range("capsule_radius_px", *self.capsule_radius_px, min_lo=0.0)
        _check_range("capsule_length_px", *self.capsule_length_px, min_lo=0.0)
        _check_range("capsule_tilt_deg", *self.capsule_tilt_deg, min_lo=-180.0)
        _check_range("disk_radius_px", *self.disk_radius_px, min_lo=0.0)

    def scale(self, height: int, width: int) -> float:
        """Factor from reference px to px of an image of `height` x `width` (module docstring)."""
        return max(height, width) / self.reference_size

    def roll_bounds(self, size: int) -> tuple[int, int]:
        """Inclusive integer bounds of the roll offset along an axis of `size` px.

        U[size/3, 2 size/3] restricted to integers: 224 -> {75, ..., 149}. The 1e-9 guards
        against 225 * (1/3) = 74.99999999999999 rounding the wrong way.
        """
        lo = math.ceil(size * self.roll_frac[0] - 1e-9)
        hi = math.floor(size * self.roll_frac[1] + 1e-9)
        if lo > hi:
            raise ValueError(
                f"image axis of {size} px is too small for roll_frac={self.roll_frac}: no integer "
                f"offset in [{size * self.roll_frac[0]:.3f}, {size * self.roll_frac[1]:.3f}]"
            )
        return lo, hi


# AugmentParams: everything one augmentation draws, so that augment = apply(sample_params(...)).
# Axis legend: nc = config.n_capsules[1] capsule slots, nd = config.n_disks[1] disk slots.
# Coordinates are (row, col) in px of the augmented image, pixel (r, c) centered at (r, c).
# A slot is drawn in full whether or not it is used; `*_active` says which slots are applied
# (slot i < N, and the set it is anchored in is non-empty), which keeps shapes fixed under jit.
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AugmentParams:
    roll: Int[Array, "2"]  # (dh, dw) px: I~(h, w) = I((h + dh) mod H, (w + dw) mod W) on M
    n_capsules: Int[Array, ""]  # N+ drawn from config.n_capsules (before the empty-boundary check)
    capsule_active: Bool[Array, "nc"]
    capsule_anchor: Int[Array, "nc 2"]  # (row, col) of a boundary pixel of M, one capsule end
    capsule_radius: Float[Array, "nc"]  # px
    capsule_length: Float[Array, "nc"]  # px, axis segment from the anchor
    capsule_tilt_deg: Float[Array, "nc"]  # deg from the vertical image axis, > 0 leans to +col
    n_disks: Int[Array, ""]  # N- drawn from config.n_disks (before the empty-M' check)
    disk_active: Bool[Array, "nd"]
    disk_center: Int[Array, "nd 2"]  # (row, col) of a pixel of M'
    disk_radius: Float[Array, "nd"]  # px
