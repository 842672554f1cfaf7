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

1. per vertex: camera-frame position; per planar patch (`mesh.py`; a patch is front or back as a
   whole): front = det(p0, p1, p2) < 0 of its deciding face (OpenCV frame);
2. per silhouette-candidate edge (edges inside a patch always cancel): net weight w = sum over
   incident faces of front * (+1 if the face runs the edge low->high vertex index, else -1);
   w = 0 for every interior edge. The edge is clipped to z >= znear in 3-D (never projected
   from behind the camera) and then projected;
3. per front face cut by the near plane: the segment joining its two clip points, weight 1;
4. each segment crossing row v (half-open in y: min(y0, y1) <= v < max(y0, y1)) adds
   w * sign(y1 - y0) at column ceil(x) of a difference array; a running sum along the row is
   the winding number; covered = winding != 0.

Fixed shapes: the (segment, row) crossings are enumerated into a buffer of `budget` slots
(prefix sum over per-segment row counts). If a view needs more (`overflow` > 0), the rows whose
crossings did not fit are filled entirely (conservative: never a hole, never a wrapped streak)
and the count of dropped crossings is returned so callers can raise the budget. The buffer
actually used is the smallest of `slot_sizes(budget)` that holds the batch's largest count, so
a generous budget costs nothing on views that need fewer crossings.

Three paths, chosen per batch by `lax.cond` (same pixels either way): if every vertex of every
image lies in front of the near plane, nothing is clipped or cut, so vertices are projected once
and steps 2-3 reduce to gathers. Otherwise (the Robotiq's base reaches behind its camera) only
the faces that straddle the near plane can be cut: those of the whole batch (their union; in a
wrist camera the same few dozen faces in every view) are compacted into `cut_slots`, or, if there
are more, every face is processed.

Layout, flagged because it breaks the "write it unbatched, vmap it" habit: the kernel takes the
batch as the *last* (minor) axis, [v, 3, b]. Every stage gathers rows (a vertex, a face) from
per-image arrays; with the batch minor each gather moves a contiguous b-vector, which XLA:CPU
runs ~50x faster than the per-element gathers `vmap` produces (face determinants of the Franka +
Robotiq: 0.0073 vs 0.39 ms per image, measured). Only the per-image difference-array scatter
is vmapped, batch-major, where that is faster.

Axis legend: v vertices, t triangles, p planar patches, e edges, s silhouette-candidate edges,
m incident faces per edge (padded), n segments (s edges [+ t cut segments]), k crossing slots
(budget), h rows, w columns, b images (minor).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int


class Topology(NamedTuple):
    """Device arrays of `mesh.Mesh` the kernel reads (a pytree; legend above)."""

    patch_faces: Int[Array, "p 3"]  # vertex triple of each patch's deciding face
    face_patch: Int[Array, " t"]
    faces: Int[Array, "t 3"]
    edge_verts: Int[Array, "e 2"]  # every edge (clip points of the near-plane path)
    face_edges: Int[Array, "t 3"]
    sil_edges: Int[Array, " s"]  # candidate edge ids into edge_verts
    sil_verts: Int[Array, "s 2"]  # = edge_verts[sil_edges]
    sil_inc_patch: Int[Array, "s m"]
    sil_inc_sign: Int[Array, "s m"]


def topology(msh) -> Topology:
    """`Topology` of a `mesh.Mesh` (host numpy -> device)."""
    return Topology(
        patch_faces=jnp.asarray(msh.faces[msh.patch_face]), face_patch=jnp.asarray(msh.face_patch),
        faces=jnp.asarray(msh.faces), edge_verts=jnp.asarray(msh.edge_verts),
        face_edges=jnp.asarray(msh.face_edges), sil_edges=jnp.asarray(msh.sil_edges),
        sil_verts=jnp.asarray(msh.edge_verts[msh.sil_edges]),
        sil_inc_patch=jnp.asarray(msh.sil_inc_patch), sil_inc_sign=jnp.asarray(msh.sil_inc_sign))


def winding_masks(
    verts_cam: Float[Array, "v 3 b"],
    topo: Topology,
    K: Float[Array, "3 3 b"],
    height: int,
    width: int,
    znear: float | Float[Array, ""],
    budget: int,
    cut_slots: int | None = None,
) -> tuple[Bool[Array, "b h w"], Int[Array, " b"]]:
    """Masks [b, h, w] of the front-facing triangles, and per image the crossings that overflowed.

    verts_cam: vertex positions in each camera's frame (OpenCV optical), m; batch minor.
    topo: the mesh's faces (counter-clockwise seen from outside, MuJoCo's winding), patches and
      edges (`Topology`). K: intrinsics per image (batch minor). budget: crossing slots per
      image (static). cut_slots: faces cut by the near plane handled per image before falling
      back to processing all faces (static; None: always all faces).
    """
    X, Y, Z = verts_cam[:, 0], verts_cam[:, 1], verts_cam[:, 2]  # [v, b]
    fx, skew, cx = K[0, 0], K[0, 1], K[0, 2]  # [b]
    fy, cy = K[1, 1], K[1, 2]

    # 1. Patches: front-facing iff det(p0, p1, p2) < 0 in the right-handed OpenCV camera frame.
    f0, f1, f2 = (topo.patch_faces[:, k] for k in range(3))
    ax, ay, az = X[f0], Y[f0], Z[f0]
    bx, by, bz = X[f1], Y[f1], Z[f1]
    qx, qy, qz = X[f2], Y[f2], Z[f2]
    det = ax * (by * qz - bz * qy) + ay * (bz * qx - bx * qz) + az * (bx * qy - by * qx)
    front = det < 0  # [p, b]

    # 2. Candidate edges: net weight (0 where both sides are front, or both back).
    w_edge = jnp.zeros(topo.sil_inc_sign.shape[:1] + front.shape[1:], jnp.int32)  # [s, b]
    for j in range(topo.sil_inc_patch.shape[1]):
        w_edge = w_edge + front[topo.sil_inc_patch[:, j]] * topo.sil_inc_sign[:, j, None]

    def project(x, y, z, ok):  # pixel coordinates of points with z >= znear (0 where not ok)
        inv_z = 1.0 / jnp.where(ok, z, 1.0)
        xn, yn = x * inv_z, y * inv_z
        return (jnp.where(ok, fx * xn + skew * yn + cx, 0.0),
                jnp.where(ok, fy * yn + cy, 0.0))

    v_in = Z >= znear  # [v, b]
    pu, pv = project(X, Y, Z, v_in)  # each vertex projected once
    e0, e1 = topo.sil_verts[:, 0], topo.sil_verts[:, 1]
    paint = lambda *seg: _paint_segments(*seg, height=height, width=width, budget=budget)

    def unclipped(_):
        # Every vertex is in front of the near plane: no clip points, no cut segments.
        return paint(pu[e0], pv[e0], pu[e1], pv[e1], w_edge, w_edge != 0)

    def clipped(face_idx, face_ok, sil_idx=None, sil_ok=None):
        # Near-plane path over candidate faces face_idx [c] (shared by the batch; face_ok [c, 1]
        # masks padding) and the silhouette candidates sil_idx [d] that the near plane cuts in
        # some image (None: all of them; sil_ok [d] masks padding; the others are wholly in
        # front or behind in every image and need no clip point). Clip points of those
        # candidates and of the candidate faces' edges come from one array op, so the cut segment
        # of a face and the silhouette edge it meets share an endpoint bit-exactly (else a row
        # could slip through the joint). Every gather takes whole rows (contiguous b-vectors):
        # indices are the same for all images.
        c = face_idx.shape[0]
        fe = topo.face_edges[face_idx]  # [c, 3]
        cut_ev = topo.edge_verts[jnp.concatenate([fe[:, 0], fe[:, 1], fe[:, 2]])]  # [3c, 2]
        s0, s1 = (e0, e1) if sil_idx is None else (e0[sil_idx], e1[sil_idx])
        xa, ya, za, xb, yb, zb = (
            jnp.concatenate([x[ends], x[cut_ev[:, k]]])
            for k, ends in ((0, s0), (1, s1)) for x in (X, Y, Z))  # [d + 3c, b]
        a_in, b_in = za >= znear, zb >= znear
        crosses = a_in != b_in
        t = jnp.where(crosses, (znear - za) / jnp.where(crosses, zb - za, 1.0), 0.0)
        cu, cv = project(xa + t * (xb - xa), ya + t * (yb - ya), jnp.full_like(za, znear),
                         crosses)  # on the near plane where the edge crosses it
        n_s, n_d = w_edge.shape[0], s0.shape[0]
        cus, cvs = cu[:n_d], cv[:n_d]
        if sil_idx is not None:  # back to all candidates' rows (rows not cut: never read)
            to = jnp.where(sil_ok, sil_idx, n_s)
            cus = jnp.zeros((n_s,) + cus.shape[1:], cus.dtype).at[to].set(cus, mode="drop")
            cvs = jnp.zeros((n_s,) + cvs.shape[1:], cvs.dtype).at[to].set(cvs, mode="drop")
        ai, bi = v_in[e0], v_in[e1]  # [s, b]
        au, av = jnp.where(ai, pu[e0], cus), jnp.where(ai, pv[e0], cvs)
        bu, bv = jnp.where(bi, pu[e1], cus), jnp.where(bi, pv[e1], cvs)
        edge_on = (ai | bi) & (w_edge != 0)

        # 3. Near-plane cut of each front face: from the clip point of the edge that leaves
        # the visible side to the clip point of the edge that enters it (the face's direction).
        # A candidate face the near plane does not cut in some image has no leaving / entering
        # edge there: no segment.
        fv = topo.faces[face_idx]  # [c, 3]
        fin = [v_in[fv[:, k]] for k in range(3)]  # [c, b]
        leave = [fin[k] & ~fin[(k + 1) % 3] for k in range(3)]
        enter = [~fin[k] & fin[(k + 1) % 3] for k in range(3)]
        cut_on = (face_ok & front[topo.face_patch[face_idx]]
                  & (leave[0] | leave[1] | leave[2])
                  & (enter[0] | enter[1] | enter[2]))

        def pick(flags, vals):  # the value of the (single) flagged edge of each face
            return jnp.where(flags[0], vals[0], jnp.where(flags[1], vals[1], vals[2]))

        ecu = [cu[n_d + k * c:n_d + (k + 1) * c] for k in range(3)]
        ecv = [cv[n_d + k * c:n_d + (k + 1) * c] for k in range(3)]
        cat = lambda x, y: jnp.concatenate([x, y])
        return paint(cat(au, pick(leave, ecu)), cat(av, pick(leave, ecv)),
                     cat(bu, pick(enter, ecu)), cat(bv, pick(enter, ecv)),
                     cat(w_edge, cut_on.astype(jnp.int32)), cat(edge_on, cut_on))

    if cut_slots is None or cut_slots >= topo.faces.shape[0]:
        cut_slots = 0  # no compaction: the full path only

    def all_faces(_):
        n_t = topo.faces.shape[0]
        return clipped(jnp.arange(n_t, dtype=jnp.int32), jnp.ones((n_t, 1), bool))

    def near_plane(_):
        if not cut_slots:
            return all_faces(None)
        # Faces the near plane cuts in some image of the batch (some vertex in front, some
        # behind): usually the same few dozen in every view; compacted into cut_slots, or all
        # faces if the batch's union has more.
        fin = [v_in[topo.faces[:, k]] for k in range(3)]
        straddle = jnp.any((fin[0] | fin[1] | fin[2]) & ~(fin[0] & fin[1] & fin[2]), axis=1)  # [t]
        sil_cut = jnp.any(v_in[e0] != v_in[e1], axis=1)  # [s] candidates the near plane cuts
        n_cut, n_sil = jnp.sum(straddle), jnp.sum(sil_cut)

        def compact(_):
            idx = jnp.nonzero(straddle, size=cut_slots, fill_value=0)[0].astype(jnp.int32)  # [c]
            sidx = jnp.nonzero(sil_cut, size=cut_slots, fill_value=0)[0].astype(jnp.int32)  # [c]
            ok = jnp.arange(cut_slots) < n_cut
            return clipped(idx, ok[:, None], sidx, jnp.arange(cut_slots) < n_sil)

        return jax.lax.cond((n_cut <= cut_slots) & (n_sil <= cut_slots), compact, all_faces, None)

    return jax.lax.cond(jnp.all(v_in), unclipped, near_plane, None)


def slot_sizes(budget: int) -> list[int]:
    """The static crossing-buffer sizes tried per batch: budget / 8, / 4, / 2 (multiples of 256,
    at least 256) and the budget itself, ascending."""
    smaller = {max(256, -(-budget // (256 * d)) * 256) for d in (8, 4, 2)}
    return sorted(k for k in smaller if k < budget) + [budget]


def _paint_segments(u0, v0, u1, v1, w, on, *, height: int, width: int, budget: int):
    """Masks [b, h, w] and overflow [b] from weighted segments [n, b] (pixel coordinates).

    4. Each active segment crossing row r (half-open in y: min(v0, v1) <= r < max(v0, v1))
    adds w * sign(v1 - v0) at column ceil(x) of a difference array; the running sum along the
    row is the winding number; covered = winding != 0.
    """
    dtype = u0.dtype
    y_lo, y_hi = jnp.minimum(v0, v1), jnp.maximum(v0, v1)
    r_first = jnp.maximum(jnp.ceil(jnp.clip(y_lo, -1.0, height)).astype(jnp.int32), 0)
    r_last = jnp.minimum(jnp.ceil(jnp.clip(y_hi, -1.0, height)).astype(jnp.int32) - 1,
                         height - 1)
    count = jnp.where(on, jnp.maximum(r_last - r_first + 1, 0), 0)
    end = jnp.cumsum(count, axis=0)  # [n, b]
    start = end - count
    total = end[-1]

    # 5. Enumerate crossings into k slots: slot j belongs to the segment whose [start, end)
    # holds j. k is the smallest of a few static sizes (budget / 8, / 4, / 2, budget) that holds
    # the batch's largest crossing count; `lax.switch` runs that branch only, so the work follows
    # the crossings the views need, not the worst-case budget (Franka + Robotiq at 224 x 224:
    # ~3,000 crossings of a 7,168 budget). From here on batch-major: each image's binary search
    # and gathers stay within its own contiguous (cache-resident) row; batch-minor they miss the
    # cache at every step.
    # Per segment: start point, du/dv, first row - first slot, signed weight (ints exact in f32).
    slope = (u1 - u0) / jnp.where(v1 != v0, v1 - v0, 1.0)
    packed = jnp.stack([u0, v0, slope, (r_first - start).astype(dtype),
                        (w * jnp.where(v1 > v0, 1, -1)).astype(dtype)], axis=-1)  # [n, b, 5]
    packed = packed.transpose(1, 0, 2)  # [b, n, 5]
    # Slot j belongs to the last non-empty segment starting at or before j: scatter each
    # non-empty segment's id to its first slot, then a running max along the slots (one scatter
    # of n and log2(k) fused maxima, instead of a log2(n)-step binary search per slot).
    seg_ids = jnp.arange(count.shape[0], dtype=jnp.int32)
    first_b = jnp.where(count > 0, start, jnp.iinfo(jnp.int32).max).T  # [b, n]; empty: dropped

    # 6. Difference array per image (column `width` is a sink right of every pixel centre);
    # column-major int16 (|winding| <= front layers), running sum down axis 0 (an associative
    # scan: ~4x faster on XLA:CPU than jnp.cumsum's reduce_window, measured at 224 x 224).
    def paint(col, row, sign):
        diff = jnp.zeros((width + 1, height), jnp.int16).at[col, row].add(sign, mode="drop")
        return (jax.lax.associative_scan(jnp.add, diff[:width], axis=0) != 0).T

    def crossings_into(k: int):
        def branch(_):
            slots = jnp.arange(k, dtype=jnp.int32)
            marks = jax.vmap(lambda f: jnp.zeros((k,), jnp.int32).at[f].max(seg_ids, mode="drop"))(
                first_b)  # [b, k]: segment id at its first slot, 0 elsewhere
            owner = jax.lax.associative_scan(jnp.maximum, marks, axis=1)  # [b, k]
            seg = jnp.take_along_axis(packed, owner[..., None], axis=1)  # [b, k, 5]
            su0, sv0, sslope, row_off, sign = (seg[..., i] for i in range(5))
            row = slots + row_off.astype(jnp.int32)  # r_first + (j - start)
            live = slots < total[:, None]
            x = su0 + (row.astype(dtype) - sv0) * sslope
            col = jnp.clip(jnp.ceil(jnp.clip(x, -1.0, width)).astype(jnp.int32), 0, width)
            sign = jnp.where(live, sign, 0.0).astype(jnp.int16)
            return jax.vmap(paint)(col, row, sign)  # [b, h, w]
        return branch

    sizes = slot_sizes(budget)
    need = jnp.max(total)
    pick = jnp.sum(jnp.asarray(sizes[:-1], jnp.int32) < need).astype(jnp.int32)
    masks = jax.lax.switch(pick, [crossings_into(k) for k in sizes], None)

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
