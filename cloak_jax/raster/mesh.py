"""Host-side mesh preparation: the end-effector geoms as triangles, grouped into pieces.

Runs once per embodiment, in numpy, outside jit. Two modes:

- "exact": every triangle of every geom is its own piece. The rasterized mask is the exact
  silhouette of MuJoCo's render meshes (up to float32 round-off); cost grows with the triangle
  count (the Franka + Robotiq end-effector has ~4k, the UMI gripper ~58k).
- "convex" (default): each mesh is cut into pieces whose convex hulls stay within `tol` m of the
  mesh surface (connected components first, then recursive cuts through the centroid across the
  widest principal axis), and each piece is replaced by its convex hull. A convex piece projects
  to a region that is convex in every image row, so the kernel merges its triangles into one span
  per row and paints a few dozen pieces instead of thousands of triangles. The trade-off: hulls
  are supersets, so the mask can only grow, by at most the projected `tol` where the mesh is
  concave (slots, notches); `experiments/bench_raster.py --what iou` measures the IoU against
  MuJoCo for both modes. Hulls are simplified no further: every hull vertex is a mesh vertex.

Primitive geoms are tessellated: boxes exactly (12 triangles); spheres, ellipsoids, capsules and
cylinders as closed polyhedra inscribed with `slices` segments around and `stacks` rings, like
MuJoCo's own renderer (whose tessellation differs slightly; the deviation is below ~0.5 % of the
radius at the defaults).

Data layout (`Pieces`): vertices stay in their geom's frame, so the kernel only needs one pose
per geom. Axis legend: g geoms, v vertices, p pieces, f triangles per piece (padded).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

MODES = ("convex", "exact")


@dataclasses.dataclass(frozen=True)
class Pieces:
    """Triangles of the mask geoms, grouped into pieces (numpy; device copies are made later).

    geom_ids: [g] MuJoCo geom ids, in the order `vert_geom` indexes.
    verts: [v, 3] float32 vertex positions in their geom's frame, m.
    vert_geom: [v] int32 index into `geom_ids` of each vertex's geom.
    faces: [p, f, 3] int32 vertex indices; padding triangles repeat vertex 0 and are invalid.
    valid: [p, f] bool, False for padding.
    """

    geom_ids: np.ndarray
    verts: np.ndarray
    vert_geom: np.ndarray
    faces: np.ndarray
    valid: np.ndarray

    @property
    def num_triangles(self) -> int:
        return int(self.valid.sum())


def geom_triangles(m: mujoco.MjModel, geom_id: int, slices: int = 32, stacks: int = 16):
    """(verts [n, 3], faces [k, 3]) of one geom in its own frame (MuJoCo's geom frame)."""
    t = int(m.geom_type[geom_id])
    size = np.asarray(m.geom_size[geom_id], dtype=np.float64)
    G = mujoco.mjtGeom
    if t == G.mjGEOM_MESH:
        mesh = int(m.geom_dataid[geom_id])
        va, vn = int(m.mesh_vertadr[mesh]), int(m.mesh_vertnum[mesh])
        fa, fn = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
        # mesh_vert is already expressed in the geom frame (re-centred at compile time).
        return m.mesh_vert[va:va + vn].astype(np.float64), m.mesh_face[fa:fa + fn].astype(np.int64)
    if t == G.mjGEOM_BOX:
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        faces = [(q[0], q[1], q[2]) for q in quads] + [(q[0], q[2], q[3]) for q in quads]
        return corners * size, np.array(faces)
    if t in (G.mjGEOM_SPHERE, G.mjGEOM_ELLIPSOID, G.mjGEOM_CAPSULE):
        r = size[0]
        radii = size[:3] if t == G.mjGEOM_ELLIPSOID else np.array([r, r, r])
        half = size[1] if t == G.mjGEOM_CAPSULE else 0.0
        # Latitude rings; a capsule repeats the equator, shifted to +-half.
        lat = np.linspace(-np.pi / 2, np.pi / 2, stacks + 1)
        lon = np.linspace(0, 2 * np.pi, slices, endpoint=False)
        rings = []
        for i, phi in enumerate(lat[1:-1], start=1):
            z_shift = 0.0 if half == 0 else (half if phi > 0 else -half)
            ring = np.stack([np.cos(phi) * np.cos(lon), np.cos(phi) * np.sin(lon),
                             np.full_like(lon, np.sin(phi))], -1) * radii
            ring[:, 2] += z_shift
            rings.append(ring)
            if half and i == stacks // 2 and stacks % 2 == 0:  # equator: split it in two
                rings[-1][:, 2] = -half
                extra = ring.copy()
                extra[:, 2] = half
                rings.append(extra)
        poles = np.array([[0, 0, -radii[2] - half], [0, 0, radii[2] + half]])
        return _lathe(rings, poles, slices)
    if t == G.mjGEOM_CYLINDER:
        lon = np.linspace(0, 2 * np.pi, slices, endpoint=False)
        circle = np.stack([np.cos(lon), np.sin(lon), np.zeros_like(lon)], -1) * size[0]
        rings = [circle + [0, 0, -size[1]], circle + [0, 0, size[1]]]
        return _lathe(rings, np.array([[0, 0, -size[1]], [0, 0, size[1]]]), slices)
    raise ValueError(f"geom {geom_id} ({m.geom(geom_id).name!r}) has type {t}: only meshes, "
                     "boxes, spheres, ellipsoids, capsules and cylinders can be rasterized")


def _lathe(rings, poles, slices):
    """Closed polyhedron from rings of `slices` vertices (bottom to top) and two pole points."""
    verts = np.concatenate(list(rings) + [poles])
    n_r = len(rings)
    bottom, top = n_r * slices, n_r * slices + 1
    faces = []
    for j in range(slices):
        k = (j + 1) % slices
        faces.append((bottom, k, j))
        faces.append((top, (n_r - 1) * slices + j, (n_r - 1) * slices + k))
        for i in range(n_r - 1):
            a, b = i * slices + j, i * slices + k
            faces += [(a, b, b + slices), (a, b + slices, a + slices)]
    return verts, np.array(faces)


def _components(faces: np.ndarray, n_verts: int) -> list[np.ndarray]:
    """Face index sets of the connected components (faces sharing a vertex)."""
    parent = np.arange(n_verts)

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b, c in faces:
        ra, rb, rc = find(a), find(b), find(c)
        parent[rb] = ra
        parent[find(rc)] = ra
    roots = np.array([find(f[0]) for f in faces])
    return [np.nonzero(roots == r)[0] for r in np.unique(roots)]


def _sample_surface(tri: np.ndarray, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """Points on triangles [k, 3, 3]: the vertices plus ~one sample per spacing^2 of area."""
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    counts = np.ceil(area / spacing**2).astype(int) + 1
    idx = np.repeat(np.arange(len(tri)), counts)
    r1, r2 = rng.random(len(idx)), rng.random(len(idx))
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    t = tri[idx]
    pts = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    return np.concatenate([tri.reshape(-1, 3), pts])


def _hull(points: np.ndarray):
    """(hull vertex positions, outward-wound faces) of a point set.

    Faces are wound counter-clockwise seen from outside (MuJoCo's convention), so back-face
    culling keeps exactly the camera-facing half. A flat set gives its 2-D hull, wound both ways.
    """
    try:
        h = ConvexHull(points)
        tri = h.simplices.copy()
        p = points[tri]
        normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        flip = np.einsum("ij,ij->i", normal, h.equations[:, :3]) < 0
        tri[flip] = tri[flip][:, ::-1]
        used, inverse = np.unique(tri, return_inverse=True)
        return points[used], inverse.reshape(-1, 3)
    except QhullError:
        pass
    c = points.mean(0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    if s[1] <= 1e-12:  # collinear: projects to a segment, covers (almost) nothing
        return points[:3], np.array([[0, 1, 2], [0, 2, 1]])
    uv = (points - c) @ vt[:2].T
    ring = ConvexHull(uv).vertices  # counter-clockwise in (u, v)
    fan = np.array([[ring[0], ring[i], ring[i + 1]] for i in range(1, len(ring) - 1)])
    faces = np.concatenate([fan, fan[:, ::-1]])
    used, inverse = np.unique(faces, return_inverse=True)
    return points[used], inverse.reshape(-1, 3)


def convex_pieces(verts, faces, tol: float, max_depth: int = 12, seed: int = 0):
    """Split one mesh into pieces whose convex hulls lie within `tol` m of the mesh surface.

    Returns a list of (hull_verts [n, 3], hull_faces [k, 3]). Every triangle of the mesh lies in
    the hull of the piece it was assigned to, so the union of hulls contains the mesh.
    """
    rng = np.random.default_rng(seed)
    tri_all = verts[faces]
    out = []
    for comp in _components(faces, len(verts)):
        stack = [(comp, 0)]
        while stack:
            sel, depth = stack.pop()
            tri = tri_all[sel]
            pts = np.unique(tri.reshape(-1, 3), axis=0)
            hv, hf = _hull(pts)
            if depth >= max_depth or len(sel) <= 1 or _hull_excess(tri, hv, hf, tol, rng) <= tol:
                out.append((hv, hf))
                continue
            # Cut across the widest principal axis through the centroid of the triangle centres.
            centres = tri.mean(1)
            mu = centres.mean(0)
            _, _, vt = np.linalg.svd(centres - mu, full_matrices=False)
            side = (centres - mu) @ vt[0] > 0
            if side.all() or (~side).all():
                out.append((hv, hf))
                continue
            stack += [(sel[side], depth + 1), (sel[~side], depth + 1)]
    return out


def _hull_excess(tri, hull_v, hull_f, tol, rng) -> float:
    """Max distance (m) from sampled points of the hull surface to the mesh piece's surface."""
    spacing = tol
    hull_pts = _sample_surface(hull_v[hull_f], spacing, rng)
    if len(hull_pts) > 200_000:  # very large piece: it is certainly worth cutting further
        return np.inf
    mesh_pts = _sample_surface(tri, spacing / 2, rng)
    dist, _ = cKDTree(mesh_pts).query(hull_pts, k=1)
    # Sampling at spacing/2 overestimates the true distance by up to ~spacing/3.
    return float(dist.max()) - spacing / 3


def prepare(m: mujoco.MjModel, geom_ids, mode: str = "convex", tol: float = 2e-4) -> Pieces:
    """Triangles of `geom_ids`, grouped for the kernel. tol: convex-mode hull tolerance, m."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    geom_ids = np.asarray(geom_ids, dtype=np.int64)
    if geom_ids.ndim != 1 or len(geom_ids) == 0:
        raise ValueError("geom_ids must be a non-empty 1-D list of geom ids")
    verts, vert_geom, pieces = [], [], []  # pieces: lists of faces in global vertex indices
    offset = 0
    for gi, g in enumerate(geom_ids):
        v, f = geom_triangles(m, int(g))
        if mode == "exact":
            parts = [(v, f[i:i + 1]) for i in range(len(f))]  # one triangle per piece
        elif int(m.geom_type[g]) == mujoco.mjtGeom.mjGEOM_MESH:
            parts = convex_pieces(v, f, tol)
        else:
            parts = [(v, f)]  # tessellated primitives are convex: one piece
        base = offset
        verts.append(v if mode == "exact" else None)
        for pv, pf in parts:
            if mode == "exact":  # share the geom's vertices across its one-triangle pieces
                pieces.append(pf + base)
                continue
            verts.append(pv)
            vert_geom.append(np.full(len(pv), gi))
            pieces.append(pf + offset)
            offset += len(pv)
        if mode == "exact":
            vert_geom.append(np.full(len(v), gi))
            offset += len(v)
    verts = [v for v in verts if v is not None]
    n_f = max(len(p) for p in pieces)
    faces = np.zeros((len(pieces), n_f, 3), np.int32)
    valid = np.zeros((len(pieces), n_f), bool)
    for i, p in enumerate(pieces):
        faces[i, :len(p)] = p
        faces[i, len(p):] = p[0, 0]
        valid[i, :len(p)] = True
    return Pieces(geom_ids=geom_ids, verts=np.concatenate(verts).astype(np.float32),
                  vert_geom=np.concatenate(vert_geom).astype(np.int32), faces=faces,
                  valid=valid)
