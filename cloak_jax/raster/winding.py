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

Axis legend: v vertices, t triangles, e edges, m incident faces per edge (padded), s segments
(e edges + t cut segments), k crossing slots (budget), h rows, w columns.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int


def winding_mask(
    verts_cam: Float[Array, "v 3"],
    faces: Int[Array, "t 3"],
    edge_verts: Int[Array, "e 2"],
    inc_face: Int[Array, "e m"],
    inc_sign: Int[Array, "e m"],
    face_edges: Int[Array, "t 3"],
    K: Float[Array, "3 3"],
    height: int,
    width: int,
    znear: float | Float[Array, ""],
    budget: int,
) -> tuple[Bool[Array, "h w"], Int[Array, ""]]:
    """Mask [h, w] of the front-facing triangles, and the number of crossings that overflowed.

    verts_cam: vertex positions in the camera frame (OpenCV optical), m.
    faces: counter-clockwise (seen from outside) vertex triples, MuJoCo's winding.
    edge_verts: unique undirected edges (low, high vertex index).
    inc_face, inc_sign: faces incident to each edge and +1 / -1 if that face runs the edge low ->
      high / high -> low; sign 0 pads. face_edges: edge id of face edge k (vertex k -> k + 1).
    budget: crossing slots (static).
    """
    dtype = verts_cam.dtype
    # 1. Faces: front-facing iff det < 0 in the right-handed OpenCV camera frame.
    p = verts_cam[faces]  # [t, 3, 3]
    det = jnp.sum(p[:, 0] * jnp.cross(p[:, 1], p[:, 2]), axis=-1)
    front = det < 0

    # 2. Edges: net weight, near-plane clipping, projection.
    w_edge = jnp.sum(jnp.where(inc_sign != 0, front[inc_face], False) * inc_sign, axis=1)
    a, b = verts_cam[edge_verts[:, 0]], verts_cam[edge_verts[:, 1]]
    za, zb = a[:, 2], b[:, 2]
    a_in, b_in = za >= znear, zb >= znear
    crosses = a_in != b_in
    t = jnp.where(crosses, (znear - za) / jnp.where(crosses, zb - za, 1.0), 0.0)
    clip = a + t[:, None] * (b - a)  # on the near plane where the edge crosses it

    K = K.astype(dtype)

    def project(x):  # [n, 3] points with z >= znear -> [n, 2] pixel coordinates
        # Elementwise, not `x @ K.T`: a tiny batched matmul is slow on XLA:CPU.
        inv_z = 1.0 / x[:, 2]
        xn, yn = x[:, 0] * inv_z, x[:, 1] * inv_z
        return jnp.stack([K[0, 0] * xn + K[0, 1] * yn + K[0, 2], K[1, 1] * yn + K[1, 2]], -1)

    safe = lambda x, ok: jnp.where(ok[:, None], x, jnp.array([0.0, 0.0, 1.0], dtype))
    clip2 = project(safe(clip, crosses))
    a2 = jnp.where(a_in[:, None], project(safe(a, a_in)), clip2)
    b2 = jnp.where(b_in[:, None], project(safe(b, b_in)), clip2)
    edge_on = (a_in | b_in) & (w_edge != 0)

    # 3. Near-plane cut of each front face: from the clip point of the edge that leaves the
    # visible side to the clip point of the edge that enters it (the face's own direction).
    v_in = verts_cam[:, 2] >= znear
    fin = v_in[faces]  # [t, 3] vertex k visible
    leaving = fin & ~jnp.roll(fin, -1, axis=1)  # edge k: vertex k visible, k + 1 not
    entering = ~fin & jnp.roll(fin, -1, axis=1)
    cut_on = front & jnp.any(leaving, axis=1) & jnp.any(entering, axis=1)
    e_leave = jnp.take_along_axis(face_edges, jnp.argmax(leaving, axis=1)[:, None], 1)[:, 0]
    e_enter = jnp.take_along_axis(face_edges, jnp.argmax(entering, axis=1)[:, None], 1)[:, 0]

    # Segments [s]: start, end (pixel coords), weight, active.
    s0 = jnp.concatenate([a2, clip2[e_leave]])
    s1 = jnp.concatenate([b2, clip2[e_enter]])
    w = jnp.concatenate([w_edge, jnp.ones_like(e_leave)]).astype(jnp.int32)
    on = jnp.concatenate([edge_on, cut_on])
    s0 = jnp.where(on[:, None], s0, 0.0)
    s1 = jnp.where(on[:, None], s1, 0.0)

    # 4. Rows crossed, half-open in y; clamped to the image.
    y_lo, y_hi = jnp.minimum(s0[:, 1], s1[:, 1]), jnp.maximum(s0[:, 1], s1[:, 1])
    r_first = jnp.ceil(jnp.clip(y_lo, -1.0, height)).astype(jnp.int32)
    r_last = jnp.ceil(jnp.clip(y_hi, -1.0, height)).astype(jnp.int32) - 1
    r_first, r_last = jnp.maximum(r_first, 0), jnp.minimum(r_last, height - 1)
    count = jnp.where(on, jnp.maximum(r_last - r_first + 1, 0), 0)
    end = jnp.cumsum(count)
    start = end - count
    total = end[-1]

    # Enumerate crossings: slot k belongs to the segment whose [start, end) holds k.
    n_seg = count.shape[0]
    owner = jnp.zeros((budget,), jnp.int32).at[jnp.where(count > 0, start, budget)].max(
        jnp.arange(n_seg, dtype=jnp.int32), mode="drop")
    owner = jax.lax.cummax(owner, axis=0)
    k = jnp.arange(budget, dtype=jnp.int32)
    row = r_first[owner] + (k - start[owner])
    live = k < total
    x0, y0, x1, y1 = s0[owner, 0], s0[owner, 1], s1[owner, 0], s1[owner, 1]
    rowf = row.astype(dtype)
    x = x0 + (rowf - y0) * (x1 - x0) / jnp.where(y1 != y0, y1 - y0, 1.0)
    col = jnp.ceil(jnp.clip(x, -1.0, width)).astype(jnp.int32)
    col = jnp.clip(col, 0, width)  # column `width` is a sink: right of every pixel centre
    sign = jnp.where(live, w[owner] * jnp.where(y1 > y0, 1, -1), 0).astype(jnp.int16)
    # Column-major difference array, int16 (|winding| <= front layers): a running sum down
    # axis 0 is ~3x faster on XLA:CPU than along the minor axis.
    diff = jnp.zeros((width + 1, height), jnp.int16).at[col, row].add(sign, mode="drop")
    mask = (jnp.cumsum(diff[:width], axis=0) != 0).T

    # Overflow: rows of crossings beyond the budget are filled (conservative).
    overflow = jnp.maximum(total - budget, 0)
    first_lost = r_first + jnp.maximum(budget - start, 0)  # first row not enumerated
    lost = (end > budget) & (count > 0)
    row_diff = jnp.zeros((height + 1,), jnp.int32)
    row_diff = row_diff.at[jnp.where(lost, jnp.minimum(first_lost, height), height)].add(1)
    row_diff = row_diff.at[jnp.where(lost, r_last + 1, height)].add(-1)
    dirty = jnp.cumsum(row_diff)[:height] > 0
    return mask | dirty[:, None], overflow
