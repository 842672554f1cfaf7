"""cloak_jax.raster against MuJoCo's own segmentation render, on small hand-written scenes.

The scene: an "arm" link (hinge) carrying a rigid "hand" body (the camera's body) with a box
palm and a non-convex L-shaped mesh, a finger on a slide joint (box) and one on a hinge
(capsule, sphere, cylinder, ellipsoid). The camera is rigid on "hand" and looks at the fingers.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cloak_jax import raster, transforms as tf
from cloak_jax.raster import kernel, mesh, render

H, W = 96, 128
K = np.array([[88.0, 0.0, 66.3], [0.0, 84.0, 45.9], [0.0, 0.0, 1.0]])  # off-centre principal point
MASK_GEOMS = ("palm", "lpart", "f1g", "f2g", "f2s", "f2c", "f2e")


def _l_prism():
    """Extruded L (non-convex), 1.2 cm thick, outward-wound faces."""
    pts = np.array([[0, 0], [0.04, 0], [0.04, 0.01], [0.01, 0.01], [0.01, 0.05], [0, 0.05]])
    n = len(pts)
    v = np.concatenate([np.c_[pts, np.zeros(n)], np.c_[pts, np.full(n, 0.012)]])
    cap = [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)]
    f = [c[::-1] for c in cap] + [(a + n, b + n, c + n) for a, b, c in cap]
    for i in range(n):
        j = (i + 1) % n
        f += [(i, j, j + n), (i, j + n, i + n)]
    return v, np.array(f)


def _scene_xml() -> str:
    v, f = _l_prism()
    return f"""<mujoco><default><geom contype='0' conaffinity='0'/></default>
<asset><mesh name='L' vertex='{' '.join(map(str, v.ravel()))}'
             face='{' '.join(map(str, f.ravel()))}'/></asset>
<worldbody>
 <body name='arm' pos='0.3 0.1 0.5'><joint name='j0' type='hinge' axis='0 1 0'/>
  <geom name='link' type='capsule' size='0.03 0.1' pos='0 0 0.15'/>
  <body name='hand' euler='0.3 0.2 0.1'>
   <geom name='palm' type='box' size='0.04 0.02 0.01' pos='0 0 -0.02'/>
   <geom name='lpart' type='mesh' mesh='L' pos='-0.02 -0.03 -0.05' euler='0.4 0 0.3'/>
   <body name='f1' pos='0.02 0 -0.04'><joint name='s1' type='slide' axis='1 0 0'/>
     <geom name='f1g' type='box' size='0.005 0.01 0.03' pos='0 0 -0.03'/></body>
   <body name='f2' pos='-0.02 0 -0.04'><joint name='h2' type='hinge' axis='0 1 0'/>
     <geom name='f2g' type='capsule' size='0.006 0.025' pos='0 0 -0.03'/>
     <geom name='f2s' type='sphere' size='0.01' pos='0 0.01 -0.06'/>
     <geom name='f2c' type='cylinder' size='0.008 0.01' pos='0.01 -0.01 -0.05' euler='1 0 0'/>
     <geom name='f2e' type='ellipsoid' size='0.012 0.006 0.009' pos='-0.01 0 -0.065'/>
   </body>
  </body>
 </body>
</worldbody></mujoco>"""


def _T_hand_cam() -> np.ndarray:
    """Nominal camera on the hand: 4 cm off in y, 1 cm up, looking down the fingers (OpenCV)."""
    T = np.eye(4)
    a = -0.4
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ Rx
    T[:3, 3] = [0.0, 0.04, 0.01]
    return T


def _rot(axis_angle: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    q = np.zeros(4)
    angle = np.linalg.norm(axis_angle)
    mujoco.mju_axisAngle2Quat(q, axis_angle / max(angle, 1e-12), angle)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def _random_case(rng):
    """qpos ~ (arm U[-1, 1] rad, slide U[-2, 2] cm, hinge U[-0.5, 0.5] rad); camera +-1 cm, +-5 deg
    (U per axis)."""
    q = np.array([rng.uniform(-1, 1), rng.uniform(-0.02, 0.02), rng.uniform(-0.5, 0.5)])
    T = _T_hand_cam()
    T[:3, 3] += rng.uniform(-0.01, 0.01, 3)
    T[:3, :3] = T[:3, :3] @ _rot(np.deg2rad(rng.uniform(-5, 5, 3)))
    return q, T


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(_scene_xml())


@pytest.fixture(scope="module")
def geom_ids(model):
    return [model.geom(n).id for n in MASK_GEOMS]


@pytest.fixture(scope="module")
def reference(model, geom_ids):
    r = raster.MujocoMaskRenderer(model, geom_ids, H, W)
    yield r
    r.close()


@pytest.fixture(scope="module", params=["exact", "spans"])
def ours(request, model, geom_ids):
    return raster.MaskRenderer(model, geom_ids, "hand", mode=request.param)


def _ref_mask(reference, q, T_hand_cam, K_=K):
    reference.set_state(q)
    return reference.render(reference.body_pose("hand") @ T_hand_cam, K_)


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_matches_mujoco_segmentation(ours, reference):
    """>= 0.99 IoU on random states and camera perturbations; a few tie pixels at most."""
    rng = np.random.default_rng(0)
    cases = [_random_case(rng) for _ in range(24)]
    qs = np.stack([c[0] for c in cases])
    Ts = np.stack([c[1] for c in cases])
    masks = np.asarray(ours(qs, Ts, K, H, W))  # one batched call
    assert masks.shape == (24, H, W) and masks.dtype == bool
    for m, (q, T) in zip(masks, cases):
        ref = _ref_mask(reference, q, T)
        assert ref.sum() > 500  # the view is not trivially empty
        assert _iou(m, ref) >= 0.99
        assert (m ^ ref).sum() <= 0.01 * ref.sum()


def test_batched_equals_single_and_one_trace(ours):
    rng = np.random.default_rng(1)
    cases = [_random_case(rng) for _ in range(3)]
    qs = np.stack([c[0] for c in cases])
    Ts = np.stack([c[1] for c in cases])
    batched = np.asarray(ours(qs.reshape(3, 1, 3), Ts.reshape(3, 1, 4, 4), K, H, W))
    assert batched.shape == (3, 1, H, W)
    before = render._render_batch._cache_size()
    for i, (q, T) in enumerate(cases):
        single = np.asarray(ours(q, T, K, H, W))
        assert single.shape == (H, W)
        np.testing.assert_array_equal(single, batched[i, 0])
    assert render._render_batch._cache_size() - before <= 1  # one trace for all single calls


# The chunk tests below render 8 images in chunks of 3 (the last padded): the kernel's shapes of 8
# and 3 images are those test_matches_mujoco (chunks of 8) and test_batched_equals_single_and_one_trace
# / test_only_gripper_joints_matter (3 images) compile, so they add no compile of their own.
N_CHUNKED, CHUNK = 8, 3


def test_chunked_batches_equal_one_call(model, geom_ids):
    """A batch above max_batch runs in padded chunks: same masks and overflow as one call."""
    rng = np.random.default_rng(14)
    cases = [_random_case(rng) for _ in range(N_CHUNKED)]
    qs, Ts = np.stack([c[0] for c in cases]), np.stack([c[1] for c in cases])
    whole = raster.MaskRenderer(model, geom_ids, "hand")
    chunked = raster.MaskRenderer(model, geom_ids, "hand", max_batch=CHUNK)
    assert N_CHUNKED % CHUNK and whole.max_batch >= N_CHUNKED  # padded chunks vs one call
    m1, o1 = whole.render(qs, Ts, K, H, W, return_overflow=True)
    m2, o2 = chunked.render(qs, Ts, K, H, W, return_overflow=True)
    assert m2.shape == (N_CHUNKED, H, W) and o2.shape == (N_CHUNKED,)
    np.testing.assert_array_equal(np.asarray(m1), np.asarray(m2))
    np.testing.assert_array_equal(np.asarray(o1), np.asarray(o2))
    with pytest.raises(ValueError, match="max_batch"):
        raster.MaskRenderer(model, geom_ids, "hand", max_batch=0)


def test_traced_chunks_map_one_kernel(model, geom_ids):
    """Inside jit, chunks run as one `lax.map` of the kernel: same masks as the eager chunks,
    shared or per-image cameras, and a program whose size does not grow with the batch."""
    rng = np.random.default_rng(15)
    cases = [_random_case(rng) for _ in range(N_CHUNKED)]
    qs, Ts = np.stack([c[0] for c in cases]), np.stack([c[1] for c in cases])
    r = raster.MaskRenderer(model, geom_ids, "hand", max_batch=CHUNK)
    eager_m, eager_o = r.render(qs, Ts, K, H, W, return_overflow=True)
    jit_m, jit_o = jax.jit(lambda q, T: r.render(q, T, K, H, W, return_overflow=True))(qs, Ts)
    np.testing.assert_array_equal(np.asarray(jit_m), np.asarray(eager_m))
    np.testing.assert_array_equal(np.asarray(jit_o), np.asarray(eager_o))
    shared = jax.jit(lambda q: r.render(q, Ts[0], K, H, W))(qs)  # one camera for all
    np.testing.assert_array_equal(np.asarray(shared), np.asarray(r.render(qs, Ts[0], K, H, W)))
    hlo = lambda n: len(jax.jit(lambda q, T: r.render(q, T, K, H, W)).lower(
        jnp.zeros((n, qs.shape[1])), jnp.broadcast_to(jnp.asarray(Ts[0]), (n, 4, 4))).as_text())
    assert hlo(32) < 1.1 * hlo(4), "traced chunks must not unroll one kernel copy per chunk"


def test_only_gripper_joints_matter(ours):
    """The camera rides on the hand: moving the arm joint leaves the mask unchanged."""
    q, T = _random_case(np.random.default_rng(2))
    qs = np.stack([q, q + [0.7, 0, 0], q + [-1.3, 0, 0]])
    m = np.asarray(ours(qs, T, K, H, W))
    np.testing.assert_array_equal(m[0], m[1])
    np.testing.assert_array_equal(m[0], m[2])
    moved = np.asarray(ours(q + [0, 0.01, 0], T, K, H, W))  # the slide finger moves
    assert (moved ^ m[0]).sum() > 20


def test_exact_and_spans_agree(model, geom_ids):
    """Two independent algorithms (winding of silhouette edges; per-triangle row spans)."""
    exact = raster.MaskRenderer(model, geom_ids, "hand", mode="exact")
    spans = raster.MaskRenderer(model, geom_ids, "hand", mode="spans")
    rng = np.random.default_rng(3)
    cases = [_random_case(rng) for _ in range(8)]
    qs, Ts = np.stack([c[0] for c in cases]), np.stack([c[1] for c in cases])
    me, ov = exact.render(qs, Ts, K, H, W, return_overflow=True)
    ms = np.asarray(spans(qs, Ts, K, H, W))
    assert not np.asarray(ov).any()
    assert (np.asarray(me) ^ ms).sum() <= 2 * len(cases)  # exact ties may break differently


def test_overflow_is_conservative_and_reported(model, geom_ids):
    """A budget too small for the view: dropped rows are filled, never holes or streaks."""
    q, T = _random_case(np.random.default_rng(11))
    full = np.asarray(raster.MaskRenderer(model, geom_ids, "hand")(q, T, K, H, W))
    tiny = raster.MaskRenderer(model, geom_ids, "hand", budget=200)
    m, overflow = tiny.render(q, T, K, H, W, return_overflow=True)
    m, overflow = np.asarray(m), int(overflow)
    assert overflow > 0
    assert not (full & ~m).any()  # superset
    extra_rows = np.nonzero((m & ~full).any(axis=1))[0]
    assert len(extra_rows) > 0 and m[extra_rows].all()  # the extra pixels are whole rows


def _near_plane_view():
    """Camera 3 mm above the palm with a 1 cm near plane: the palm is cut open."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.01, 0.0, -0.007]  # the palm's top face is at z = -0.01 of the hand
    return np.array([0.2, 0.0, 0.1]), T


def test_near_plane_cut(ours, model, geom_ids):
    """The near plane cuts the palm: matches MuJoCo (which clips at the same plane)."""
    znear = 0.01
    q, T = _near_plane_view()
    ref = raster.MujocoMaskRenderer(model, geom_ids, H, W, znear=znear)
    ours_near = raster.MaskRenderer(model, geom_ids, "hand", mode=ours.mode, znear=znear)
    try:
        r = _ref_mask(ref, q, T)
    finally:
        ref.close()
    m = np.asarray(ours_near(q, T, K, H, W))
    assert 0 < r.sum() < H * W  # the cut is visible: neither empty nor full
    assert _iou(m, r) >= 0.99
    assert (m ^ r).sum() <= 0.002 * H * W  # culls and clips like OpenGL


def test_near_plane_paths_agree(model, geom_ids):
    """The three exact paths (nothing clipped / straddling faces compacted / all faces) give
    the same pixels; in one batch, each image is what it is alone, whichever path the batch took."""
    r = raster.MaskRenderer(model, geom_ids, "hand", znear=0.01)
    q_cut, T_cut = _near_plane_view()
    rng = np.random.default_rng(12)
    # 1 + 7 = 8 images, the batch of test_matches_mujoco's chunks: at the default cut_slots (the
    # compacted path) this is that test's compiled program (znear is an argument of it)
    cases = [_random_case(rng) for _ in range(7)]  # nothing behind the near plane
    qs = np.stack([q_cut] + [c[0] for c in cases])
    Ts = np.stack([T_cut] + [c[1] for c in cases])
    alone = [np.asarray(r(q, T, K, H, W)) for q, T in zip(qs, Ts)]  # 1st: cut; others: not
    n_t = r.mesh.num_triangles
    assert 2 < r.cut_slots < n_t  # the default compacts
    for slots in (n_t, r.cut_slots, 2):  # all faces; compacted; too few slots -> all-faces fallback
        r.cut_slots = slots
        m, ov = r.render(qs, Ts, K, H, W, return_overflow=True)
        assert not np.asarray(ov).any()
        for got, want in zip(np.asarray(m), alone):
            np.testing.assert_array_equal(got, want)


def test_geometry_behind_camera_is_clipped_not_wrapped(model, geom_ids):
    """Camera looking away from all geoms: empty. A mask never 'wraps' through infinity."""
    r = raster.MaskRenderer(model, geom_ids, "hand", mode="exact")
    T = np.eye(4)  # OpenCV z = hand +z; every mask geom lies at hand z < -0.01, behind it
    T[:3, 3] = [0.0, 0.0, 0.005]
    m = np.asarray(r(np.zeros(3), T, K, H, W))
    assert m.dtype == bool and not m.any()


def test_box_filling_the_view_and_straddling_the_camera_plane():
    """A big box 5 cm ahead covers every pixel; one that straddles z = 0 matches MuJoCo."""
    xml = """<mujoco><worldbody><body name='b'><joint type='slide'/>
      <geom name='big' type='box' size='1 1 0.01' pos='0 0 0.06' contype='0' conaffinity='0'/>
      <geom name='bar' type='box' size='0.003 0.3 0.02' pos='0.006 0 0' euler='0.3 0 0'
            contype='0' conaffinity='0'/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    T = np.eye(4)  # camera at the origin of b, looking along +z
    full = raster.MaskRenderer(m, [0], "b", mode="exact", znear=0.001)
    out = np.asarray(full(np.zeros(1), T, K, H, W))
    assert out.all()
    for mode in ("exact", "spans"):
        bar = raster.MaskRenderer(m, [1], "b", mode=mode, znear=0.001)
        ref = raster.MujocoMaskRenderer(m, [1], H, W, znear=0.001)
        try:
            ref.set_state(np.zeros(1))
            r = ref.render(T, K)
        finally:
            ref.close()
        o = np.asarray(bar(np.zeros(1), T, K, H, W))
        assert 0 < r.sum() < H * W
        assert _iou(o, r) >= 0.99


def test_empty_and_full_no_nan_in_spans():
    """Spans are finite ints for degenerate, edge-on, behind-camera and padding triangles."""
    tris = np.array([
        [[0, 0, 1], [1, 0, 1], [0, 1, 1]],  # in front
        [[0, 0, -1], [1, 0, -1], [0, 1, -1]],  # behind
        [[0, 0, 1], [0, 0, 2], [0, 0, 3]],  # degenerate (a line through the camera)
        [[0, -1, 1], [0, 1, 1], [0, 0, 2]],  # edge-on: its plane holds the camera centre
        [[-5, -5, 0.5], [5, -5, 0.5], [0, 9, -0.5]],  # straddles the near plane, huge
    ], np.float32)
    lo, hi = kernel.triangle_row_spans(tris, np.ones(5, bool), K, H, W, 0.01, cull_back=False)
    lo, hi = np.asarray(lo), np.asarray(hi)
    assert lo.dtype == np.int32 and (lo >= 0).all() and (lo <= W).all() and (hi >= -1).all()
    assert (lo[1:4] > hi[1:4]).all()  # behind / degenerate / edge-on cover nothing
    assert (lo[0] <= hi[0]).any() and (lo[4] <= hi[4]).any()


def test_dilate_matches_opencv_disk():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(4)
    mask = rng.random((40, 50)) > 0.985
    for r in (1, 2, 3, 5):
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        disk = (yy**2 + xx**2 <= r * r).astype(np.uint8)
        want = cv2.dilate(mask.astype(np.uint8), disk, borderValue=0) > 0
        got = np.asarray(jax.jit(kernel.dilate, static_argnums=1)(mask, r))
        np.testing.assert_array_equal(got, want)


def test_render_mask_dilates(ours):
    q, T = _random_case(np.random.default_rng(5))
    m0 = np.asarray(ours(q, T, K, H, W))
    m2 = np.asarray(ours(q, T, K, H, W, dilate_px=2))
    np.testing.assert_array_equal(m2, np.asarray(kernel.dilate(m0, 2)))
    assert m2.sum() > m0.sum()


def test_render_mask_with_embodiment_like(model, geom_ids):
    """`render_mask` reads mj_model / ee_geoms / wrist_camera.body from an Embodiment."""
    emb = types.SimpleNamespace(mj_model=model, ee_geoms=np.array(geom_ids),
                                wrist_camera=types.SimpleNamespace(body="hand"))
    q, T = _random_case(np.random.default_rng(7))
    m = np.asarray(raster.render_mask(emb, q, T, K, H, W))
    direct = raster.MaskRenderer(model, geom_ids, "hand")
    np.testing.assert_array_equal(m, np.asarray(direct(q, T, K, H, W)))
    assert raster.mask_renderer(emb) is raster.mask_renderer(emb)  # prepared once


def test_primitive_tessellation_is_closed_and_outward(model):
    for name in ("palm", "f2g", "f2s", "f2c", "f2e"):
        v, f = mesh.geom_triangles(model, model.geom(name).id)
        tri = v[f]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        # Divergence theorem: outward winding gives a positive volume ...
        assert np.einsum("ij,ij->i", tri[:, 0], normal).sum() / 6 > 0
        # ... and every edge appears once in each direction (closed, consistently wound).
        edges = {(a, b) for a, b, c in f} | {(b, c) for a, b, c in f} | {(c, a) for a, b, c in f}
        assert all((b, a) in edges for a, b in edges)


def test_planar_patches_of_a_box_and_a_cylinder(model):
    """Box: 6 patches (one per side), 12 candidate edges (the diagonals never silhouette).
    Cylinder (caps are fans around a centre vertex): each cap is one patch, each side quad its
    own; the cap spokes and the quad diagonals are dropped, the rims and quad sides kept."""
    box = mesh.prepare(model, [model.geom("palm").id])
    assert len(box.patch_face) == 6 and len(box.sil_edges) == 12
    assert len(box.edge_verts) == 18
    cyl = mesh.prepare(model, [model.geom("f2c").id])
    slices = 32
    assert len(cyl.patch_face) == 2 + slices
    assert len(cyl.sil_edges) == len(cyl.edge_verts) - 2 * slices - slices


def _embodiment_vs_mujoco(emb, r, seed: int, h: int = 72, w: int = 128):
    """(IoUs, MuJoCo mask pixel counts, max overflow) of renderer r vs MuJoCo's segmentation of
    emb's unsimplified mask geoms, at open, closed and one random opening, cameras moved by up
    to +-1 cm / +-5 deg."""
    rng = np.random.default_rng(seed)
    g = np.array([0.0, 1.0, rng.uniform()])
    q = np.asarray(emb.qpos(np.broadcast_to(emb.arm_home(), (3, len(emb.arm_joints))), g))
    T = np.stack([tf.perturb_pose(emb.wrist_camera.T_ee_cam, rng, 0.01, 5.0, sampling="box") for _ in g])
    Kc = emb.wrist_camera.K(h, w)
    masks, ov = r.render(q, T, Kc, h, w, return_overflow=True)
    ref = raster.MujocoMaskRenderer(emb.mj_model, emb.ee_geoms, h, w, znear=r.znear)
    ious, sizes = [], []
    try:
        for m, qi, Ti in zip(np.asarray(masks), q, T):
            ref.set_state(qi)
            want = ref.render(ref.body_pose(emb.wrist_camera.body) @ Ti, Kc)
            ious.append(_iou(m, want))
            sizes.append(int(want.sum()))
    finally:
        ref.close()
    return ious, sizes, int(np.max(np.asarray(ov)))


def test_embodiments_match_mujoco():
    """Real end-effectors (source and one target): a few random openings and +-1 cm / +-5 deg
    camera perturbations vs MuJoCo's segmentation, at a small size. (The >= 200-sample
    acceptance per embodiment is `experiments/bench_raster.py --what iou`.)"""
    from cloak_jax import robots

    for name in ("franka_robotiq", "yam"):
        try:
            emb = robots.load(name)
        except robots.MissingAssetWheel as err:
            pytest.skip(str(err))
        ious, sizes, overflow = _embodiment_vs_mujoco(emb, raster.mask_renderer(emb), seed=13)
        assert overflow == 0 and min(sizes) > 200, name
        assert min(ious) >= 0.98, name  # >= 0.99 at 180 x 320 (bench)


def test_simplified_source_gripper_stays_close_to_mujoco():
    """simplify=0.75 (quadric decimation on the host) keeps a quarter of the Robotiq's triangles
    and still matches MuJoCo's render of the *unsimplified* meshes (>= 0.98 at this small size;
    the >= 0.99 acceptance at 180 x 320 is `bench_raster.py --what iou --simplify 0.75`)."""
    from cloak_jax import robots

    emb = robots.load("franka_robotiq")
    exact = raster.mask_renderer(emb)
    fast = raster.mask_renderer(emb, simplify=0.75)
    assert fast.mesh.num_triangles < 0.3 * exact.mesh.num_triangles
    assert len(fast.mesh.sil_edges) < 0.4 * len(exact.mesh.sil_edges)
    ious, sizes, _ = _embodiment_vs_mujoco(emb, fast, seed=21)
    assert min(sizes) > 200 and min(ious) >= 0.98
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="simplify"):
            raster.MaskRenderer(emb.mj_model, emb.ee_geoms, emb.wrist_camera.body, simplify=bad)


def test_simplify_mesh_keeps_small_meshes_and_reduces_large_ones(model):
    """Meshes below SIMPLIFY_MIN_FACES are returned as they are; a fine sphere is decimated to
    about the asked fraction and stays on the sphere (quadric error, vertices near radius)."""
    v, f = mesh.geom_triangles(model, model.geom("lpart").id)
    v2, f2 = mesh.simplify_mesh(v, f, 0.5)
    assert v2 is v and f2 is f
    sphere = mujoco.MjSpec()
    sphere.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.05, 0, 0])
    m = sphere.compile()
    v, f = mesh.geom_triangles(m, 0, slices=64, stacks=32)
    v2, f2 = mesh.simplify_mesh(v, f, 0.75)
    assert 0.2 * len(f) <= len(f2) <= 0.3 * len(f)
    r = np.linalg.norm(v2, axis=1)
    assert np.all(np.abs(r - 0.05) < 0.05 * 0.05)


def test_chunks_spread_over_several_cpu_devices():
    """With 2 CPU devices, chunks alternate between them: same masks as one device."""
    import os
    import subprocess
    import sys

    script = f"""
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np, sys
sys.path.insert(0, {os.path.dirname(__file__)!r})
import test_raster as t
from cloak_jax import raster
assert len(jax.local_devices()) == 2
m = t.mujoco.MjModel.from_xml_string(t._scene_xml())
ids = [m.geom(n).id for n in t.MASK_GEOMS]
rng = np.random.default_rng(3)
cases = [t._random_case(rng) for _ in range(t.N_CHUNKED)]
qs, Ts = np.stack([c[0] for c in cases]), np.stack([c[1] for c in cases])
one = raster.MaskRenderer(m, ids, "hand", max_batch=8).render(qs, Ts, t.K, t.H, t.W)
r = raster.MaskRenderer(m, ids, "hand", max_batch=t.CHUNK)
two = r.render(qs, Ts, t.K, t.H, t.W)
assert len(r._on_device) == 2, r._on_device.keys()
np.testing.assert_array_equal(np.asarray(one), np.asarray(two))
print("OK")
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]


def test_render_wrist_rgb_uses_the_exact_pinhole():
    """A small white sphere at a known point lands where K projects it, off-centre principal
    point included (a fovy-only, centred camera would put it ~14 px off)."""
    from cloak_jax import mj_render

    xml = """<mujoco><asset><material name='glow' emission='1' rgba='1 1 1 1'/></asset>
      <worldbody><body name='ee'><joint type='slide'/>
      <geom type='sphere' size='0.01' pos='0.03 -0.02 0.3' material='glow'
            contype='0' conaffinity='0'/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    K_off = np.array([[100.0, 0, 75.0], [0, 100.0, 40.0], [0, 0, 1]])  # 96 x 128, off centre
    emb = types.SimpleNamespace(
        mj_model=m, nq=1, check_qpos=lambda q: np.asarray(q),
        wrist_camera=types.SimpleNamespace(body="ee", T_ee_cam=np.eye(4), K=lambda h, w: K_off))
    rgb = mj_render.render_wrist_rgb(emb, np.zeros(1), H, W)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    bright = rgb.max(axis=2) > 60
    v, u = np.nonzero(bright)
    assert 20 <= len(u) <= 60  # a disk of radius ~3.3 px
    want = K_off @ np.array([0.03, -0.02, 0.3])
    np.testing.assert_allclose([u.mean(), v.mean()], want[:2] / want[2], atol=0.6)
    with pytest.raises(ValueError, match="principal point"):
        mj_render.check_K(K_off * [[1, 1, 3], [1, 1, 3], [1, 1, 1]], H, W)


# --- bad input ------------------------------------------------------------------------------


def test_bad_intrinsics(ours):
    q, T = _random_case(np.random.default_rng(8))
    K_big = np.array([[700.0, 0, 650], [0, 700, 361], [0, 0, 1]])  # 1280 x 720 values
    with pytest.raises(ValueError, match="does not match a 96 x 128"):
        ours(q, T, K_big, H, W)
    K_droid = np.array([[175.0, 0, 162], [0, 175, 90], [0, 0, 1]])  # a 180 x 320 camera
    raster.check_intrinsics(K_droid, 180, 320)
    with pytest.raises(ValueError, match="does not match a 320 x 180"):
        ours(q, T, K_droid, 320, 180)  # height and width swapped
    with pytest.raises(ValueError, match="positive focal"):
        ours(q, T, K * np.array([[-1, 1, 1], [1, 1, 1], [1, 1, 1]]), H, W)
    with pytest.raises(ValueError, match=r"\[..., 3, 3\]"):
        ours(q, T, K[:2], H, W)


def test_bad_T_ee_cam(ours):
    q, T = _random_case(np.random.default_rng(9))
    scaled = T.copy()
    scaled[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="not a rigid transform"):
        ours(q, scaled, K, H, W)
    mirrored = T.copy()
    mirrored[:3, 0] *= -1
    with pytest.raises(ValueError, match="not a rigid transform"):
        ours(q, mirrored, K, H, W)
    bottom = T.copy()
    bottom[3, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        ours(q, bottom, K, H, W)


def test_one_rule_for_intrinsics_and_poses(ours, model):
    """`transforms.check_K` / `check_rigid` are the rule of every caller: the rasterizer,
    MuJoCo's camera (`mj_render.set_scene_camera`) and calibration reject the same inputs."""
    from cloak_jax import mj_render

    q, T = _random_case(np.random.default_rng(12))
    skew = K.copy()
    skew[0, 1] = 0.5
    edge = K.copy()
    edge[0, 2] = 0.1 * W  # inside the image but outside its middle half
    scene = mujoco.MjvScene(model, maxgeom=10)
    for bad, match in ((skew, "zero skew"), (edge, "does not match a 96 x 128")):
        with pytest.raises(ValueError, match=match):
            ours(q, T, bad, H, W)
        with pytest.raises(ValueError, match=match):
            mj_render.set_scene_camera(scene, np.eye(4), bad, H, W, 0.01, 10.0)
    np.testing.assert_array_equal(tf.check_K(np.stack([K, K]), H, W), np.stack([K, K]))  # batched: the rasterizer's
    with pytest.raises(ValueError, match=r"\[3, 3\]"):
        tf.check_K(np.stack([K, K]), H, W, batched=False)  # one camera: MuJoCo's
    # float32 rounding of a rotation passes; a scaled block, a mirror or a wrong shape do not
    T32 = T.astype(np.float32)
    np.testing.assert_array_equal(tf.check_rigid(T32), T32.astype(np.float64))
    assert tf.is_rigid(T32) and not tf.is_rigid(np.stack([T, T])) and not tf.is_rigid(2 * T)
    with pytest.raises(ValueError, match="not a rigid transform"):
        tf.check_rigid(np.stack([T, np.diag([1.0, 1.0, -1.0, 1.0])]), "T_ee_cam_init")
    with pytest.raises(ValueError, match="T_world_cam: expected a 4x4 pose"):
        mj_render.set_scene_camera(scene, np.stack([T, T]), K, H, W, 0.01, 10.0)
    with pytest.raises(ValueError, match="4x4 pose"):
        tf.check_rigid(np.eye(3), "T_src_trg")


def test_perturb_pose_draws_are_its_contract():
    """Same generator state -> the same pose, drawn in the documented order (so seeded probe
    views, toy data and synthetic episodes keep their numbers), within the documented bounds."""
    from scipy.spatial.transform import Rotation

    from cloak_jax.calibration import synthetic

    T0 = tf.make_T(tf.euler_xyz_to_matrix([0.3, -0.2, 1.0]), [0.05, 0.0, 0.1])
    for seed in range(20):
        box = tf.perturb_pose(T0, np.random.default_rng(seed), 0.01, 5.0, sampling="box")
        r = np.random.default_rng(seed)
        w, t = np.deg2rad(r.uniform(-5, 5, 3)), r.uniform(-0.01, 0.01, 3)  # rotation vector, then t
        np.testing.assert_allclose(box[:3, :3], T0[:3, :3] @ Rotation.from_rotvec(w).as_matrix(), atol=1e-15)
        np.testing.assert_allclose(box[:3, 3], T0[:3, 3] + t, atol=1e-15)
        np.testing.assert_array_equal(box, raster.perturb(T0, np.random.default_rng(seed)))  # the old name
        ball = tf.perturb_pose(T0, np.random.default_rng(seed), 0.006, 3.0, sampling="ball")
        np.testing.assert_array_equal(ball, synthetic.perturb(T0, np.random.default_rng(seed), 0.006, 3.0))
        assert np.linalg.norm(ball[:3, 3] - T0[:3, 3]) <= 0.006
        angle = Rotation.from_matrix(ball[:3, :3] @ T0[:3, :3].T).magnitude()
        assert 0 <= np.rad2deg(angle) <= 3.0 + 1e-9
        tf.check_rigid(box), tf.check_rigid(ball)
    a, b = (tf.perturb_pose(T0, np.random.default_rng(s), 0.01, 5.0) for s in (0, 1))
    assert not np.allclose(a, b)
    with pytest.raises(ValueError, match="sampling must be one of"):
        tf.perturb_pose(T0, np.random.default_rng(0), 0.01, 5.0, sampling="cube")


def test_geom_poses_stand_in_for_qpos_and_match_mujoco(ours, model, geom_ids):
    """`geom_poses` are MuJoCo's T_body_geom = T_world_body^-1 T_world_geom, and rendering from them
    (one state for many cameras, the calibration solver's use) gives the qpos path's pixels."""
    rng = np.random.default_rng(11)
    cases = [_random_case(rng) for _ in range(3)]
    qs = np.stack([c[0] for c in cases])
    P = ours.geom_poses(qs.reshape(3, 1, 3))
    assert P.R_bg.shape == (3, 1, len(geom_ids), 3, 3) and P.p_bg.shape == (3, 1, len(geom_ids), 3)
    d = mujoco.MjData(model)
    body = model.body("hand").id
    for i, q in enumerate(qs):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        R_wb, p_wb = d.xmat[body].reshape(3, 3), d.xpos[body]
        for j, g in enumerate(geom_ids):
            np.testing.assert_allclose(P.R_bg[i, 0, j], R_wb.T @ d.geom_xmat[g].reshape(3, 3), atol=1e-5)
            np.testing.assert_allclose(P.p_bg[i, 0, j], R_wb.T @ (d.geom_xpos[g] - p_wb), atol=1e-6)
    Ts = np.stack([c[1] for c in cases])
    one = raster.GeomPoses(*(np.broadcast_to(a[0, 0], (3,) + a.shape[2:]) for a in P))  # state 0, 3 cameras
    np.testing.assert_array_equal(np.asarray(ours(one, Ts, K, H, W)),
                                  np.asarray(ours(np.stack([qs[0]] * 3), Ts, K, H, W)))
    with pytest.raises(ValueError, match="GeomPoses must hold"):
        ours(raster.GeomPoses(P.R_bg[..., :2, :, :], P.p_bg[..., :2, :]), Ts[0], K, H, W)


def test_batch_shape_mismatch(ours):
    q, T = _random_case(np.random.default_rng(10))
    with pytest.raises(ValueError, match="batch shape mismatch"):
        ours(np.stack([q] * 4), np.stack([T] * 3), K, H, W)
    with pytest.raises(ValueError, match="batch shape mismatch"):
        ours(np.stack([q] * 4), T, np.stack([K] * 2), H, W)
    with pytest.raises(ValueError, match="nq"):
        ours(q[:2], T, K, H, W)
