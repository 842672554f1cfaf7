"""The fast exact kernel: silhouette edges -> signed row crossings -> winding count -> mask.

Coverage rule: the same as `kernel.py` (pixel centres, closed near plane z >= znear, back faces
culled like MuJoCo's OpenGL renderer), computed differently:

A pixel is covered iff at least one front-facing triangle covers it. All front-facing triangles
project with the same 2-D orientation, so the number of front layers over a pixel is the
winding number of their (near-clipped) outlines around it, i.e. the sum of signed crossings of
a horizontal ray from the pixel to the left. Summed over all front faces, an edge shared by two
front faces cancels; only *silhouette* edges (front on one side, back or nothing on the other)
and the segments where the near plane cuts a front face remain. Those are few (the outline of
the mask plus inner silhouettes), so the work per image row is tiny:

1. per vertex: camera-frame position; per face: front = det(p0, p1, p2) < 0 (OpenCV frame);
2. per edge: net weight w = sum over incident faces of front * (+1 if the face runs the edge
   low->high vertex index, else -1); w = 0 for every interior edge. The edge is clipped to
   z >= znear in 3-D (never projected from behind the camera) and then projected;
3. per front face cut by the near plane: the segment joining its two clip points, weight 1;
4. each segment crossing row v (half-open in y: min(y0, y1) <= v < max(y0, y1)) adds
   w * sign(y1 - y0) at column ceil(x) of a difference array; a running sum along the row is
   the winding number; covered = winding != 0.

Fixed shapes: the (segment, row) crossings are enumerated into a buffer of `budget` slots
(prefix sum over per-segment row counts). If a view needs more (`overflow` > 0), the rows whose
crossings did not fit are filled entirely (conservative: never a hole, never a wrapped streak)
and the count of dropped crossings is returned so callers can raise the budget.

Layout, flagged because it breaks the "write it unbatched, vmap it" habit: the kernel takes the
batch as the *last* (minor) axis, [v, 3, b]. Every stage gathers rows (a vertex, a face) from
per-image arrays; with the batch minor each gather moves a contiguous b-vector, which XLA:CPU
runs ~50x faster than the per-element gathers `vmap` produces (face determinants of the Franka +
Robotiq: 0.0073 vs 0.39 ms per image, measured). Only the per-image difference-array scatter
is vmapped, batch-major, where that is faster.

Axis legend: v vertices, t triangles, e edges, m incident faces per edge (padded), s segments
(e edges + t cut segments), k crossing slots (budget), h rows, w columns, b images (minor).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int


def winding_masks(
    verts_cam: Float[Array, "v 3 b"],
    faces: Int[Array, "t 3"],
    edge_verts: Int[Array, "e 2"],
    inc_face: Int[Array, "e m"],
    inc_sign: Int[Array, "e m"],
    face_edges: Int[Array, "t 3"],
    K: Float[Array, "3 3 b"],
    height: int,
    width: int,
    znear: float | Float[Array, ""],
    budget: int,
) -> tuple[Bool[Array, "b h w"], Int[Array, " b"]]:
    """Masks [b, h, w] of the front-facing triangles, and per image the crossings that overflowed.

    verts_cam: vertex positions in each camera's frame (OpenCV optical), m; batch minor.
    faces: counter-clockwise (seen from outside) vertex triples, MuJoCo's winding.
    edge_verts: unique undirected edges (low, high vertex index).
    inc_face, inc_sign: faces incident to each edge and +1 / -1 if that face runs the edge low ->
      high / high -> low; sign 0 pads. face_edges: edge id of face edge k (vertex k -> k + 1).
    K: intrinsics per image (batch minor). budget: crossing slots per image (static).
    """
    X, Y, Z = verts_cam[:, 0], verts_cam[:, 1], verts_cam[:, 2]  # [v, b]
    dtype = X.dtype
    fx, skew, cx = K[0, 0], K[0, 1], K[0, 2]  # [b]
    fy, cy = K[1, 1], K[1, 2]

    # 1. Faces: front-facing iff det(p0, p1, p2) < 0 in the right-handed OpenCV camera frame.
    f0, f1, f2 = faces[:, 0], faces[:, 1], faces[:, 2]
    ax, ay, az = X[f0], Y[f0], Z[f0]
    bx, by, bz = X[f1], Y[f1], Z[f1]
    qx, qy, qz = X[f2], Y[f2], Z[f2]
    det = ax * (by * qz - bz * qy) + ay * (bz * qx - bx * qz) + az * (bx * qy - by * qx)
    front = det < 0  # [t, b]

    # 2. Edges: net weight (0 for edges between two front faces), clip to z >= znear, project.
    w_edge = jnp.zeros(front.shape[:0] + (edge_verts.shape[0], front.shape[1]), jnp.int32)
    for j in range(inc_face.shape[1]):
        w_edge = w_edge + front[inc_face[:, j]] * inc_sign[:, j, None]
    e0, e1 = edge_verts[:, 0], edge_verts[:, 1]
    xa, ya, za = X[e0], Y[e0], Z[e0]
    xb, yb, zb = X[e1], Y[e1], Z[e1]
    a_in, b_in = za >= znear, zb >= znear
    crosses = a_in != b_in
    t = jnp.where(crosses, (znear - za) / jnp.where(crosses, zb - za, 1.0), 0.0)
    clip_x, clip_y = xa + t * (xb - xa), ya + t * (yb - ya)  # on the near plane if it crosses

    def project(x, y, z, ok):  # pixel coordinates of points with z >= znear (0 where not ok)
        inv_z = 1.0 / jnp.where(ok, z, 1.0)
        xn, yn = x * inv_z, y * inv_z
        return (jnp.where(ok, fx * xn + skew * yn + cx, 0.0),
                jnp.where(ok, fy * yn + cy, 0.0))

    cu, cv = project(clip_x, clip_y, jnp.full_like(za, znear), crosses)
    au, av = project(xa, ya, za, a_in)
    bu, bv = project(xb, yb, zb, b_in)
    au, av = jnp.where(a_in, au, cu), jnp.where(a_in, av, cv)
    bu, bv = jnp.where(b_in, bu, cu), jnp.where(b_in, bv, cv)
    edge_on = (a_in | b_in) & (w_edge != 0)

    # 3. Near-plane cut of each front face: from the clip point of the edge that leaves the
    # visible side to the clip point of the edge that enters it (the face's own direction).
    v_in = Z >= znear
    fin = [v_in[f0], v_in[f1], v_in[f2]]
    leave = [fin[k] & ~fin[(k + 1) % 3] for k in range(3)]
    enter = [~fin[k] & fin[(k + 1) % 3] for k in range(3)]
    cut_on = front & (leave[0] | leave[1] | leave[2]) & (enter[0] | enter[1] | enter[2])

    def pick(flags, vals):  # the value of the (single) flagged edge of each face
        return jnp.where(flags[0], vals[0], jnp.where(flags[1], vals[1], vals[2]))

    ecu = [cu[face_edges[:, k]] for k in range(3)]
    ecv = [cv[face_edges[:, k]] for k in range(3)]
    su, sv = pick(leave, ecu), pick(leave, ecv)
    tu, tv = pick(enter, ecu), pick(enter, ecv)

    # Segments [s, b]: start (u0, v0), end (u1, v1), weight, active.
    u0 = jnp.concatenate([au, su])
    v0 = jnp.concatenate([av, sv])
    u1 = jnp.concatenate([bu, tu])
    v1 = jnp.concatenate([bv, tv])
    w = jnp.concatenate([w_edge, cut_on.astype(jnp.int32)])
    on = jnp.concatenate([edge_on, cut_on])

    # 4. Rows crossed, half-open in y; clamped to the image.
    y_lo, y_hi = jnp.minimum(v0, v1), jnp.maximum(v0, v1)
    r_first = jnp.maximum(jnp.ceil(jnp.clip(y_lo, -1.0, height)).astype(jnp.int32), 0)
    r_last = jnp.minimum(jnp.ceil(jnp.clip(y_hi, -1.0, height)).astype(jnp.int32) - 1,
                         height - 1)
    count = jnp.where(on, jnp.maximum(r_last - r_first + 1, 0), 0)
    end = jnp.cumsum(count, axis=0)  # [s, b]
    start = end - count
    total = end[-1]

    # 5. Enumerate crossings: slot k belongs to the segment whose [start, end) holds k.
    slots = jnp.arange(budget, dtype=jnp.int32)
    owner = jax.vmap(lambda e: jnp.searchsorted(e, slots, side="right", method="scan"),
                     in_axes=1, out_axes=1)(end)  # [k, b]
    owner = jnp.minimum(owner, end.shape[0] - 1)
    packed = jnp.stack([u0, v0, u1, v1, (r_first - start).astype(dtype),
                        (w * jnp.where(v1 > v0, 1, -1)).astype(dtype)], axis=-1)  # [s, b, 6]
    seg = jnp.take_along_axis(packed, owner[..., None], axis=0)  # [k, b, 6]
    su0, sv0, su1, sv1, row_off, sign = (seg[..., i] for i in range(6))
    row = slots[:, None] + row_off.astype(jnp.int32)  # r_first + (k - start)
    live = slots[:, None] < total[None]
    x = su0 + (row.astype(dtype) - sv0) * (su1 - su0) / jnp.where(sv1 != sv0, sv1 - sv0, 1.0)
    col = jnp.clip(jnp.ceil(jnp.clip(x, -1.0, width)).astype(jnp.int32), 0, width)
    sign = jnp.where(live, sign, 0.0).astype(jnp.int16)

    # 6. Difference array per image (column `width` is a sink right of every pixel centre);
    # column-major int16 (|winding| <= front layers), running sum down axis 0.
    def paint(col, row, sign):
        diff = jnp.zeros((width + 1, height), jnp.int16).at[col, row].add(sign, mode="drop")
        return (jnp.cumsum(diff[:width], axis=0) != 0).T

    masks = jax.vmap(paint)(col.T, row.T, sign.T)  # [b, h, w]

    # Overflow (rare): fill the rows whose crossings did not fit (conservative).
    overflow = jnp.maximum(total - budget, 0)

    def fill_lost_rows(masks):
        first_lost = r_first + jnp.maximum(budget - start, 0)
        lost = (end > budget) & (count > 0)

        def dirty_rows(first_lost, r_last, lost):
            d = jnp.zeros((height + 1,), jnp.int32)
            d = d.at[jnp.where(lost, jnp.minimum(first_lost, height), height)].add(1)
            d = d.at[jnp.where(lost, r_last + 1, height)].add(-1)
            return jnp.cumsum(d)[:height] > 0

        dirty = jax.vmap(dirty_rows, in_axes=1)(first_lost, r_last, lost)  # [b, h]
        return masks | dirty[:, :, None]

    masks = jax.lax.cond(jnp.any(overflow > 0), fill_lost_rows, lambda m: m, masks)
    return masks, overflow
