"""Fixed-shape geometry on one H x W pixel grid: shapes rasterized analytically, mask boundary,
and uniform sampling of a pixel from a mask.

Conventions (all kernels in `cloak_jax.augment`):
- Coordinates are (row, col) in px; pixel (r, c) has its center at (r, c) (no +0.5). A shape
  covers a pixel when the pixel's center lies in the closed shape.
- The boundary of a mask M is the set of pixels of M with at least one 4-neighbour outside M.
  Outside the image counts as inside M: the image border is where the camera's view ends, not
  the silhouette's edge, so a gripper entering from the bottom edge has no boundary along that
  edge, and capsules are anchored only on its visible contour (the same choice as cv2.erode's
  default border). A full mask therefore has an empty boundary.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, UInt32


def _pixel_centers(shape: tuple[int, int]) -> tuple[Float[Array, "h 1"], Float[Array, "1 w"]]:
    h, w = shape
    return jnp.arange(h, dtype=jnp.float32)[:, None], jnp.arange(w, dtype=jnp.float32)[None, :]


def capsule_mask(
    anchor: Float[Array, "2"],
    tilt_deg: Float[Array, ""],
    length: Float[Array, ""],
    radius: Float[Array, ""],
    shape: tuple[int, int],
) -> Bool[Array, "h w"]:
    """Pixels within `radius` px of the segment from `anchor` (row, col) of `length` px.

    The segment starts at the anchor and points up the image (towards row 0), tilted by
    `tilt_deg` from the vertical image axis; positive tilt leans its far end towards +col.
    (The paper fixes the axis, not its sign; a wrist camera sees the gripper enter from the
    bottom, so "up" grows the silhouette into the scene, like an extra finger.)
    """
    theta = jnp.deg2rad(tilt_deg)
    d_row, d_col = -jnp.cos(theta), jnp.sin(theta)  # unit axis direction
    rows, cols = _pixel_centers(shape)
    p_row, p_col = rows - anchor[0], cols - anchor[1]
    # Closest point of the segment: projection onto the unit axis, clamped to [0, length].
    t = jnp.clip(p_row * d_row + p_col * d_col, 0.0, length)
    dist2 = (p_row - t * d_row) ** 2 + (p_col - t * d_col) ** 2
    return dist2 <= radius**2


def disk_mask(
    center: Float[Array, "2"], radius: Float[Array, ""], shape: tuple[int, int]
) -> Bool[Array, "h w"]:
    """Pixels within `radius` px of `center` (row, col)."""
    rows, cols = _pixel_centers(shape)
    return (rows - center[0]) ** 2 + (cols - center[1]) ** 2 <= radius**2


def boundary(mask: Bool[Array, "h w"]) -> Bool[Array, "h w"]:
    """Pixels of `mask` with a 4-neighbour outside it; outside the image counts as inside."""
    padded = jnp.pad(mask, 1, constant_values=True)
    interior = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mask & ~interior


def sample_pixels(words: UInt32[Array, "n"], mask: Bool[Array, "h w"]) -> tuple[Int[Array, "n 2"], Bool[Array, ""]]:
    """n pixels drawn independently and uniformly from the pixels of `mask` (with replacement),
    one random uint32 word each (e.g. from `jax.random.bits`).

    Returns (row, col) int32 of each draw and whether `mask` has any pixel; for an empty mask the
    draws are (0, 0) and must be ignored. Draw k ~ U{0, ..., count - 1} (word mod count; bias
    < count / 2**32, about 1e-5 at 224 x 224) and return the k-th mask pixel in row-major order,
    found in two small steps: its row from the running count of mask pixels per row [H], then
    its column from the running count along that row [W]. Fixed-shape and loop-free: no
    [H * W] running count, no [n, H * W] Gumbel noise.
    """
    h, w = mask.shape
    # Row counts summed in int16 from int8: on XLA CPU this is ~5x faster than an int32 sum of
    # the bool mask (measured 4 vs 22 ms for 256 x 224 x 224); exact while W < 32768.
    row_counts = jnp.sum(mask.astype(jnp.int8), axis=1, dtype=jnp.int16).astype(jnp.int32)  # [h]
    row_cum = jnp.cumsum(row_counts)  # row_cum[r] = #mask pixels in rows <= r
    total = row_cum[-1]
    k = (words % jnp.maximum(total, 1).astype(jnp.uint32)).astype(jnp.int32)  # k ~ U{0, ..., total - 1}
    # The first index whose running count exceeds k = the number of running counts <= k.
    row = jnp.minimum(jnp.sum(row_cum[None, :] <= k[:, None], axis=1), h - 1)  # [n]
    k_in_row = k - (row_cum[row] - row_counts[row])  # rank of the pixel within its row
    col_cum = jnp.cumsum(mask[row].astype(jnp.int32), axis=1)  # [n, w]
    col = jnp.minimum(jnp.sum(col_cum <= k_in_row[:, None], axis=1), w - 1)  # [n]
    nonempty = total > 0
    rc = jnp.stack([row, col], axis=-1).astype(jnp.int32)
    return jnp.where(nonempty, rc, 0), nonempty
