"""Pseudo-ground-truth gripper mask from an episode's own wrist frames (supplement, Alg. 1).

DROID's wrist view has two properties the mask exploits: the gripper occupies roughly the same
image region in every episode, and its pixels are dark with low temporal variance compared with
the moving scene. Over the episode's gripper-open frames (g < tau_open; **g = 0 is open**),
inside a crop where the gripper always appears, we compute per pixel the temporal median of the
grayscale intensity and its temporal standard deviation, keep the pixels below the (spatial)
median of each score — M_int (dark) and M_std (rigid) — and intersect them:
M_gt = M_int ∩ M_std. A dark background is dark but not rigid; a solid table that never moves
in the view is rigid but (in general) not dark; only the gripper is both.

Shapes: ``N`` frames (padded; `valid` marks real ones), ``H x W`` image. Fixed shapes throughout
so a batch of episodes of different lengths vmaps without Python loops.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, UInt8

# ITU-R BT.601 luma, as cv2.cvtColor(RGB2GRAY).
_LUMA = jnp.array([0.299, 0.587, 0.114], dtype=jnp.float32)


@dataclasses.dataclass(frozen=True)
class Crop:
    """Image region (pixel rows [top, bottom), columns [left, right)) where the gripper lives."""

    top: int
    bottom: int
    left: int
    right: int

    def check(self, height: int, width: int) -> None:
        if not (0 <= self.top < self.bottom <= height and 0 <= self.left < self.right <= width):
            raise ValueError(
                f"crop {self} lies outside the {height} x {width} image (need 0 <= top < bottom <= "
                f"{height} and 0 <= left < right <= {width})"
            )

    def as_mask(self, height: int, width: int) -> Bool[Array, "h w"]:
        r = jnp.arange(height)[:, None]
        c = jnp.arange(width)[None, :]
        return (r >= self.top) & (r < self.bottom) & (c >= self.left) & (c < self.right)

    @staticmethod
    def fraction(height: int, width: int, top=0.4, left=0.25, bottom=1.0, right=1.0) -> "Crop":
        """A crop given as image fractions; the default is DROID's lower part of the wrist view."""
        return Crop(int(round(top * height)), int(round(bottom * height)), int(round(left * width)),
                    int(round(right * width)))


def _masked_median(x: Float[Array, "n p"], keep: Bool[Array, " n"]) -> Float[Array, " p"]:
    """Median over the kept rows of x (lower median for even counts), fixed shape."""
    big = jnp.finfo(x.dtype).max
    xs = jnp.sort(jnp.where(keep[:, None], x, big), axis=0)
    k = jnp.maximum(jnp.sum(keep) - 1, 0) // 2
    return jnp.take(xs, k, axis=0)


def pseudo_gt_mask(
    frames: UInt8[Array, "n h w 3"],
    gripper: Float[Array, " n"],
    valid: Bool[Array, " n"],
    crop: Crop,
    tau_open: float = 0.1,
) -> tuple[Bool[Array, "h w"], Array]:
    """(M_gt [H, W] bool, number of open frames used). Pure; jit/vmap over episodes.

    M_gt is False outside the crop. With no usable open frame the mask is all False and the
    count is 0 (the caller flags the episode).
    """
    n, h, w, _ = frames.shape
    use = valid & (gripper < tau_open)
    gray = jnp.einsum("nhwc,c->nhw", frames.astype(jnp.float32), _LUMA)
    g = gray[:, crop.top:crop.bottom, crop.left:crop.right].reshape(n, -1)  # n p
    cnt = jnp.sum(use)
    med = _masked_median(g, use)
    wts = use.astype(jnp.float32)[:, None]
    mean = jnp.sum(g * wts, axis=0) / jnp.maximum(cnt, 1)
    std = jnp.sqrt(jnp.sum(((g - mean) ** 2) * wts, axis=0) / jnp.maximum(cnt, 1))
    # "below the median of each score": the spatial median over the crop's pixels
    m_int = med < jnp.median(med)
    m_std = std < jnp.median(std)
    inside = (m_int & m_std & (cnt > 0)).reshape(crop.bottom - crop.top, crop.right - crop.left)
    full = jnp.zeros((h, w), bool).at[crop.top:crop.bottom, crop.left:crop.right].set(inside)
    return full, cnt
