"""The rasterization kernel: camera-frame triangles -> per-row pixel spans -> boolean mask.

Pure JAX, one image, no batch axis (the package vmaps it in exactly one place, `render.py`).

Coverage rule (the contract every test checks against MuJoCo's OpenGL render):
  pixel (u, v), integer OpenCV coordinates = the pixel's *centre*, is covered iff the ray from
  the camera centre through it, r(u, v) = K^-1 [u, v, 1], meets some triangle at a depth
  z in [znear, inf) of the camera frame (OpenCV optical: x right, y down, z forward).
  Boundaries count as inside (OpenGL breaks such exact ties with its top-left rule; a tie needs
  an edge to pass exactly through a pixel centre, which random poses never produce).

How, without any division by depth (so nothing behind the camera can wrap around): for a
triangle (p0, p1, p2) in the camera frame, with e_k the cross product of the two other vertices
and det = p0 . (p1 x p2), the ray r is a non-negative combination of the vertices iff
sign(det) e_k . r >= 0 for k = 0, 1, 2 (homogeneous "edge functions", Olano & Greer 1997), and
the hit point then has depth z = det / (r . n) with n = e0 + e1 + e2, so z >= znear iff
|det| / znear - sign(det) n . r >= 0. All four tests are affine in (u, v). For one image row v each
test bounds u from one side, so each (triangle, row) is one closed interval of columns
[ceil(lo), floor(hi)]: the near plane clips the triangle exactly, the image border clips by
clamping, and a triangle whose plane holds the camera centre (det = 0) covers nothing.
Back-facing triangles are culled by default, as MuJoCo's renderer does (this only matters for
open meshes, or where the near plane cuts a closed one open).

Spans can be merged per *piece*, a set of triangles whose covered region is convex in every
row (e.g. a closed convex hull), whose row coverage is then one interval [min lo, max hi];
`render.py`'s "spans" mode uses one triangle per piece. Spans are painted with a difference
array. This kernel costs O(triangles x rows); `winding.py` is the fast one (same pixels).

Axis legend: p pieces, f triangles per piece (padded), h rows, w columns.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

_BIG = 1e30  # stands in for +-infinity in span bounds (finite, so 0 * _BIG stays 0)


def triangle_row_spans(
    tris_cam: Float[Array, "*t 3 3"],
    valid: Bool[Array, "*t"],
    K: Float[Array, "3 3"],
    height: int,
    width: int,
    znear: float | Float[Array, ""],
    cull_back: bool = True,
) -> tuple[Int[Array, "*t h"], Int[Array, "*t h"]]:
    """Inclusive column span [lo, hi] of each triangle in each row; empty spans have lo > hi.

    tris_cam: triangle vertices in the camera frame, in m (last axes: vertex, xyz).
    valid: False for padding triangles (they cover nothing).
    K: pinhole intrinsics (upper triangular; skew allowed). height, width: image size in px.
    znear: near clip plane, in m along the optical axis.
    cull_back: skip back-facing triangles, as MuJoCo's OpenGL renderer does (front-facing:
      vertices counter-clockwise seen from the camera, i.e. det < 0 in the right-handed OpenCV
      frame). It changes nothing for closed meshes unless the near plane cuts them open.
    Returns lo, hi int32, clamped to the image: lo in [0, width], hi in [-1, width - 1].
    """
    p0, p1, p2 = tris_cam[..., 0, :], tris_cam[..., 1, :], tris_cam[..., 2, :]
    e0, e1, e2 = jnp.cross(p1, p2), jnp.cross(p2, p0), jnp.cross(p0, p1)
    det = jnp.sum(p0 * e0, axis=-1)
    sgn = jnp.sign(det)
    n = e0 + e1 + e2
    # Four half-spaces g_k . r + c_k >= 0 in ray space; axis -2 indexes k.
    g = jnp.stack([e0, e1, e2, -n], axis=-2) * sgn[..., None, None]
    c = jnp.stack([jnp.zeros_like(det)] * 3 + [jnp.abs(det) / znear], axis=-1)
    # r(u, v) = Kinv[:, 0] u + Kinv[:, 1] v + Kinv[:, 2], so g . r + c = a u + b v + d.
    Kinv = jnp.linalg.inv(K.astype(tris_cam.dtype))
    a = g @ Kinv[:, 0]
    b = g @ Kinv[:, 1]
    d = g @ Kinv[:, 2] + c
    # Per row v: a u + (b v + d) >= 0 bounds u from below if a > 0, from above if a < 0, and is
    # a yes/no test of the row if a == 0.
    rows = jnp.arange(height, dtype=tris_cam.dtype)
    rhs = b[..., None] * rows + d[..., None]  # [*t, 4, h]
    pos, neg = a > 0, a < 0
    inv_a = 1.0 / jnp.where(pos | neg, a, 1.0)
    bound = -rhs * inv_a[..., None]
    lo = jnp.max(jnp.where(pos[..., None], bound, -_BIG), axis=-2)
    hi = jnp.min(jnp.where(neg[..., None], bound, _BIG), axis=-2)
    row_ok = jnp.all(jnp.where((pos | neg)[..., None], True, rhs >= 0), axis=-2)
    facing = det < 0 if cull_back else det != 0
    ok = row_ok & (valid & facing)[..., None]
    # Clamp before the int cast (|bound| may be ~1e30); empty spans become lo = w, hi = -1.
    lo_i = jnp.ceil(jnp.clip(lo, -1.0, width)).astype(jnp.int32)
    hi_i = jnp.floor(jnp.clip(hi, -1.0, width)).astype(jnp.int32)
    lo_i = jnp.clip(lo_i, 0, width)
    hi_i = jnp.clip(hi_i, -1, width - 1)
    empty = ~ok | (lo_i > hi_i)
    return jnp.where(empty, width, lo_i), jnp.where(empty, -1, hi_i)


def piece_row_spans(
    pieces_cam: Float[Array, "p f 3 3"],
    valid: Bool[Array, "p f"],
    K: Float[Array, "3 3"],
    height: int,
    width: int,
    znear: float | Float[Array, ""],
    cull_back: bool = True,
) -> tuple[Int[Array, "p h"], Int[Array, "p h"]]:
    """Row spans of convex pieces: the min/max over each piece's triangle spans."""
    lo, hi = triangle_row_spans(pieces_cam, valid, K, height, width, znear, cull_back)
    return jnp.min(lo, axis=1), jnp.max(hi, axis=1)


def paint_scatter(lo: Int[Array, "p h"], hi: Int[Array, "p h"], width: int) -> Bool[Array, "h w"]:
    """Same mask by a difference array: +1 at lo, -1 after hi, running sum > 0. Work p*h + h*w."""
    n_p, height = lo.shape
    empty = lo > hi
    # Out-of-range column index (width + 1) for empty spans: `mode="drop"` skips them.
    start = jnp.where(empty, width + 1, lo)
    stop = jnp.where(empty, width + 1, hi + 1)
    row = jnp.broadcast_to(jnp.arange(height, dtype=jnp.int32), (n_p, height))
    diff = jnp.zeros((height, width + 1), jnp.int32)
    diff = diff.at[row, start].add(1, mode="drop")
    diff = diff.at[row, stop].add(-1, mode="drop")
    return jnp.cumsum(diff, axis=1)[:, :width] > 0


def dilate(mask: Bool[Array, "h w"], radius: int) -> Bool[Array, "h w"]:
    """Binary dilation by a disk of `radius` px (offsets dy^2 + dx^2 <= radius^2).

    The disk is a union of horizontal runs, one per dy, of half-width floor(sqrt(r^2 - dy^2)):
    a 1-D max filter per distinct half-width, then a shifted OR per dy.
    """
    if radius <= 0:
        return mask
    r = int(radius)
    h, w = mask.shape
    m = mask.astype(jnp.uint8)
    padded = jnp.pad(m, ((r, r), (r, r)))
    runs = {}
    out = jnp.zeros((h, w), jnp.uint8)
    for dy in range(-r, r + 1):
        half = int((r * r - dy * dy) ** 0.5 + 1e-9)
        if half not in runs:
            runs[half] = jax.lax.reduce_window(
                padded, jnp.uint8(0), jax.lax.max, (1, 2 * half + 1), (1, 1),
                ((0, 0), (half, half)))
        out = jnp.maximum(out, runs[half][r + dy: r + dy + h, r: r + w])
    return out.astype(bool)
