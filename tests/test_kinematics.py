"""MJX kinematics against MuJoCo's own mj_kinematics and an independent URDF FK."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import _yam
from cloak_jax import kinematics, robots
from mj_reference import frame_reference

N_CONFIGS = 1000
POS_TOL = 1e-5  # m
ROT_TOL = 1e-5  # rad (float32 kernels; measured max ~1.3e-6)


def _rot_angle(Ra, Rb):
    """Geodesic angle between rotation stacks, stable for small angles."""
    return 2 * np.arcsin(np.clip(np.linalg.norm(Ra - Rb, axis=(-2, -1)) / (2 * np.sqrt(2)), 0, 1))


@pytest.mark.parametrize("name", ["franka_robotiq", "franka_hand", "franka_umi", "yam"])
def test_mjx_fk_matches_mj_kinematics(name):
    e = _yam.load(name)  # robots.load, or a skip naming the extra for the YAM
    rng = np.random.default_rng(0)
    q = np.asarray(e.qpos(e.random_arm_q(rng, N_CONFIGS), rng.uniform(0, 1, N_CONFIGS)), dtype=np.float64)
    P = jax.tree.map(np.asarray, kinematics.forward(e, q))
    m, d = e.mj_model, mujoco.MjData(e.mj_model)
    pos_err = rot_err = 0.0
    for i in range(N_CONFIGS):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        for mine, ref in [(P.xpos[i], d.xpos), (P.geom_xpos[i], d.geom_xpos), (P.site_xpos[i], d.site_xpos)]:
            pos_err = max(pos_err, np.abs(mine - ref).max())
        for mine, ref in [(P.xmat[i], d.xmat), (P.geom_xmat[i], d.geom_xmat), (P.site_xmat[i], d.site_xmat)]:
            rot_err = max(rot_err, _rot_angle(mine.astype(np.float64), ref.reshape(-1, 3, 3)).max())
    assert pos_err < POS_TOL, pos_err
    assert rot_err < ROT_TOL, rot_err


def test_site_poses_shapes_and_batch_consistency():
    e = robots.load("franka_robotiq")
    rng = np.random.default_rng(1)
    q = np.asarray(e.qpos(e.random_arm_q(rng, 6).reshape(2, 3, 7), rng.uniform(0, 1, (2, 3))))
    pos, rot = kinematics.site_poses(e, q, e.tip_sites)
    assert pos.shape == (2, 3, 2, 3) and rot.shape == (2, 3, 2, 3, 3)
    p1, r1 = kinematics.site_poses(e, q[1, 2], e.tip_sites)
    assert p1.shape == (2, 3)
    np.testing.assert_allclose(np.asarray(pos[1, 2]), np.asarray(p1), atol=1e-6)
    assert np.all(np.isfinite(np.asarray(pos)))


def test_camera_pose_is_ee_times_T_ee_cam():
    e = robots.load("franka_robotiq")
    q = np.asarray(e.qpos(e.arm_home(), 0.3), dtype=np.float64)
    T = np.asarray(kinematics.camera_pose(e, q))
    m, d = e.mj_model, mujoco.MjData(e.mj_model)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    cam = m.camera("wrist").id
    np.testing.assert_allclose(T[:3, 3], d.cam_xpos[cam], atol=1e-5)
    # MuJoCo's camera looks along -z with y up: its frame is ours with y and z flipped.
    np.testing.assert_allclose(T[:3, :3] @ np.diag([1, -1, -1]), d.cam_xmat[cam].reshape(3, 3), atol=1e-5)
    # batched T_ee_cam broadcasts
    Ts = np.stack([e.wrist_camera.T_ee_cam] * 4)
    assert kinematics.camera_pose(e, q, Ts).shape == (4, 4, 4)


def test_pure_kernel_jits_and_vmaps_with_model_as_argument():
    e = robots.load("franka_umi")
    f = jax.jit(jax.vmap(lambda m, q: kinematics.fk(m, q).site_xpos, in_axes=(None, 0)))
    q = jnp.asarray(e.qpos(np.stack([e.arm_home()] * 3), jnp.array([0.0, 0.5, 1.0])))
    out = f(e.mjx_model, q)
    assert out.shape == (3, e.mj_model.nsite, 3)


def test_robotiq_tips_match_pytorch_kinematics_on_its_urdf():
    pk = pytest.importorskip("pytorch_kinematics", reason="dev extra: pip install -e '.[dev]'")
    import torch

    from cloak_jax.robots.assets import asset_path

    e = robots.load("franka_robotiq")
    desc = e.desc.end_effector
    urdf = asset_path(desc.package, desc.path, e.name)
    # The airo URDF carries Drake collision-filter tags with an undeclared namespace; drop them.
    text = "\n".join(line for line in urdf.read_text().splitlines() if "drake:" not in line)
    chain = pk.build_chain_from_urdf(text.encode()).to(dtype=torch.float64)
    gs = np.linspace(0, 1, 17)
    q = np.asarray(e.qpos(np.stack([e.arm_home()] * len(gs)), gs), dtype=np.float64)
    m = e.mj_model
    # ours: tips in the Robotiq's base_link frame, from MJX's FK of the 17 states padded to
    # N_CONFIGS rows (test_mjx_fk_matches_mj_kinematics's compiled batch: no compile of its own)
    P = kinematics.forward(e, np.concatenate([q, np.repeat(q[-1:], N_CONFIGS - len(q), 0)]))
    tips, base = [m.site(s).id for s in e.tip_sites], m.body("robotiq/base_link").id
    tip_pos = np.asarray(P.site_xpos, np.float64)[: len(q), tips]  # [17, 2, 3]
    base_pos = np.asarray(P.xpos, np.float64)[: len(q), base, None]  # [17, 1, 3]
    base_rot = np.asarray(P.xmat, np.float64)[: len(q), base]  # [17, 3, 3]
    ours = np.einsum("bji,bnj->bni", base_rot, tip_pos - base_pos)
    # reference: pytorch-kinematics on the same URDF, joints from our qpos (names without prefix)
    th = {}
    for jn in chain.get_joint_parameter_names():
        th[jn] = torch.tensor(q[:, m.joint("robotiq/" + jn).qposadr[0]], dtype=torch.float64)
    fk = chain.forward_kinematics(th)
    ref = []
    for site in e.tip_sites:
        s = m.site(site)
        link = m.body(m.site_bodyid[s.id]).name.removeprefix("robotiq/")
        offset = torch.tensor(np.r_[m.site_pos[s.id], 1.0], dtype=torch.float64)
        ref.append((fk[link].get_matrix() @ offset)[:, :3].numpy())
    ref = np.stack(ref, axis=1)
    np.testing.assert_allclose(ours, ref, atol=1e-4)


def test_bad_qpos_errors():
    e = robots.load("franka_robotiq")
    with pytest.raises(ValueError, match="nq = 13"):
        kinematics.site_poses(e, np.zeros(12), e.tip_sites)
    q = np.zeros(13)
    q[3] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        kinematics.forward(e, q)
    q[3] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        kinematics.camera_pose(e, q)
    with pytest.raises(ValueError, match="no site named"):
        kinematics.site_poses(e, np.zeros(13), ["nope"])


def test_mjx_model_first_built_inside_jit_holds_no_tracers():
    """Embodiment.mjx_model accessed first under jit caches concrete arrays (reusable later)."""
    import jax

    emb = robots.load("franka_umi")
    emb.__dict__.pop("mjx_model", None)  # as if never built
    q = np.zeros(emb.nq, np.float32)
    first = jax.jit(lambda q: kinematics.fk(emb.mjx_model, q).xpos.sum())(q)
    again = jax.jit(lambda q: 2.0 * kinematics.fk(emb.mjx_model, q).xpos.sum())(q)
    np.testing.assert_allclose(float(again), 2.0 * float(first), rtol=1e-6)


@pytest.mark.parametrize("name", ["franka_umi", "franka_hand", "yam", "franka_robotiq"])
def test_chain_frames_match_mujoco_and_mjx(name):
    """kinematics.chain_frames (the IK's own FK) == mj_kinematics poses and mj_jacSite /
    mj_jacBody Jacobians (float64, 1e-10), and == MJX's FK."""
    from mujoco import mjx

    e = _yam.load(name)
    m, d = e.mj_model, mujoco.MjData(e.mj_model)
    frames = [("site", e.tip_sites[0]), ("site", e.tip_sites[1]), ("body", e.ee_body)]
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        ch = kinematics.chain(m, frames)
        f = jax.jit(kinematics.chain_frames)
        m64 = mjx.put_model(m)
        fk = jax.jit(lambda q: kinematics.fk(m64, q))
        for _ in range(10):
            q = np.asarray(e.qpos(e.random_arm_q(rng, 1)[0], rng.uniform()), np.float64)
            pos, rot, jp, jr = map(np.asarray, f(ch, jnp.asarray(q)))
            P = fk(jnp.asarray(q))
            d.qpos[:] = q
            for k, (kind, nm) in enumerate(frames):
                ref_p, ref_R, Jp, Jr = frame_reference(m, d, kind, nm)
                mjx_p = np.asarray(P.site_xpos[m.site(nm).id] if kind == "site" else P.xpos[m.body(nm).id])
                np.testing.assert_allclose(pos[k], ref_p, atol=1e-10)
                np.testing.assert_allclose(rot[k], ref_R, atol=1e-10)
                np.testing.assert_allclose(jp[k], Jp, atol=1e-10)
                np.testing.assert_allclose(jr[k], Jr, atol=1e-10)
                np.testing.assert_allclose(pos[k], mjx_p, atol=1e-9)
