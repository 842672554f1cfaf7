"""Embodiment library: names, loading, qpos mapping, tips, camera, bad input."""

import importlib.util
import time

import mujoco
import numpy as np
import pytest

from cloak_jax import robots
from cloak_jax.robots import assets
from cloak_jax.robots.camera_fit import tip_pixels

HAS_I2RT = importlib.util.find_spec("i2rt") is not None
ALL = ["franka_robotiq", "franka_hand", "franka_umi", "yam"]


def _load(name):
    if name == "yam" and not HAS_I2RT:
        pytest.skip("yam needs the optional extra: pip install -e '.[yam]'")
    return robots.load(name)


@pytest.fixture(params=ALL)
def emb(request):
    return _load(request.param)


def test_names_lists_the_four_embodiments():
    assert sorted(robots.names()) == sorted(ALL)
    assert robots.names()[0] == "franka_robotiq"


@pytest.mark.parametrize("name", ALL)
def test_each_loads_fast_uncached(name):
    if name == "yam" and not HAS_I2RT:
        pytest.skip("yam needs the optional extra: pip install -e '.[yam]'")
    t = time.perf_counter()
    robots._load_cached.__wrapped__(str(robots.description_path(name).resolve()))
    assert time.perf_counter() - t < 10.0


def test_api_fields(emb):
    m = emb.mj_model
    assert isinstance(m, mujoco.MjModel)
    assert emb.nq == m.nq
    assert len(emb.tip_sites) == 2 and all(m.site(s).id >= 0 for s in emb.tip_sites)
    assert m.camera(robots.WRIST_CAMERA).id >= 0
    assert m.body(emb.wrist_camera.body).id == m.cam_bodyid[m.camera("wrist").id]
    assert len(emb.ee_geoms) > 0
    # every ee geom hangs below the flange, and every visual geom below the flange is an ee geom
    flange = m.body(emb.ee_body).id
    for g in range(m.ngeom):
        b, below = m.geom_bodyid[g], False
        while b:
            below |= b == flange
            b = m.body_parentid[b]
        assert below == (g in emb.ee_geoms)
    T = emb.wrist_camera.T_ee_cam
    assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    K = emb.wrist_camera.K(180, 320)
    assert K.shape == (3, 3) and 0 < K[0, 2] < 320 and 0 < K[1, 2] < 180


def test_franka_arm_joints_in_droid_order():
    e = robots.load("franka_robotiq")
    assert e.arm_joints == tuple(f"panda_joint{i}" for i in range(1, 8))


def test_qpos_open_closed_and_monotone_tip_distance(emb):
    m, d = emb.mj_model, mujoco.MjData(emb.mj_model)
    arm = emb.arm_home()
    dist = []
    for g in np.linspace(0, 1, 21):
        q = np.asarray(emb.qpos(arm, g), dtype=np.float64)
        assert q.shape == (emb.nq,)
        np.testing.assert_allclose(q[emb.arm_qadr], arm, atol=1e-6)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        dist.append(np.linalg.norm(d.site("tip_left").xpos - d.site("tip_right").xpos))
    dist = np.array(dist)
    assert np.all(np.diff(dist) < 0), f"tip distance not strictly decreasing in g: {dist}"
    # g = 0 / 1 put the finger joints at the described open / closed ends
    lo = np.asarray(emb.gripper_q(0.0))
    hi = np.asarray(emb.gripper_q(1.0))
    assert not np.allclose(lo, hi)
    assert dist[-1] < 0.015  # fully closed: tips (nearly) meet (the YAM pads touch only distally)


def test_robotiq_opening_is_85mm_and_linkage_coupled():
    e = robots.load("franka_robotiq")
    m, d = e.mj_model, mujoco.MjData(e.mj_model)
    d.qpos[:] = np.asarray(e.qpos(e.arm_home(), 0.0), dtype=np.float64)
    mujoco.mj_kinematics(m, d)
    opening = np.linalg.norm(d.site("tip_left").xpos - d.site("tip_right").xpos)
    assert abs(opening - 0.085) < 0.003, opening
    # Four-bar: every coupled joint follows the driver as the URDF's mimic tags say.
    q = np.asarray(e.qpos(e.arm_home(), 0.6), dtype=np.float64)
    drv = q[m.joint("robotiq/finger_joint").qposadr[0]]
    np.testing.assert_allclose(drv, 0.48, atol=1e-6)
    for name, sign in [("left_inner_knuckle_joint", 1), ("left_inner_finger_joint", -1),
                       ("right_outer_knuckle_joint", 1), ("right_inner_knuckle_joint", 1),
                       ("right_inner_finger_joint", -1)]:
        np.testing.assert_allclose(q[m.joint("robotiq/" + name).qposadr[0]], sign * drv, atol=1e-6)


def test_qpos_batches_and_jits(emb):
    import jax

    arm = np.stack([emb.arm_home()] * 6).reshape(2, 3, -1)
    g = np.linspace(0, 1, 6).reshape(2, 3)
    q = jax.jit(emb.qpos)(arm, g)
    assert q.shape == (2, 3, emb.nq)
    np.testing.assert_allclose(np.asarray(q[1, 2]), np.asarray(emb.qpos(arm[1, 2], g[1, 2])), atol=1e-6)


def test_left_tip_appears_left_in_wrist_image(emb):
    uv = tip_pixels(emb, 0.0)
    assert uv[0, 0] < uv[1, 0], uv
    assert np.all((uv >= 0) & (uv < [320, 180])), f"tips outside the 320 x 180 wrist view: {uv}"


@pytest.mark.parametrize("name", ["franka_hand", "yam"])
def test_target_tips_appear_where_robotiq_jaws_do(name):
    trg = _load(name)
    src = robots.load("franka_robotiq")
    err = np.linalg.norm(tip_pixels(trg, 0.0) - tip_pixels(src, 0.0), axis=-1)
    assert np.all(err < 6.0), err  # pixels at 320 x 180


def test_K_rescales_with_pixel_centre_convention():
    cam = robots.load("franka_robotiq").wrist_camera
    K = cam.K(720, 1280)
    np.testing.assert_allclose(K, cam.K_native)
    K4 = cam.K(180, 320)
    # pixel centre u maps to (u + 0.5) / 4 - 0.5
    np.testing.assert_allclose(K4[0, 2], (cam.K_native[0, 2] + 0.5) / 4 - 0.5)
    np.testing.assert_allclose(K4[0, 0], cam.K_native[0, 0] / 4)
    with pytest.raises(ValueError, match="positive"):
        cam.K(0, 320)


# ----------------------------------------------------------------------------- bad input


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="franka_robotiq.*franka_umi|Valid names") as e:
        robots.load("franka_robotic")
    assert "Did you mean 'franka_robotiq'" in str(e.value)
    for n in ALL:
        assert n in str(e.value)


def test_qpos_bad_input():
    e = robots.load("franka_robotiq")
    with pytest.raises(ValueError, match="7 arm joints"):
        e.qpos(np.zeros(6), 0.0)
    with pytest.raises(ValueError, match="finite"):
        e.qpos(np.full(7, np.nan), 0.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        e.qpos(np.zeros(7), 1.5)


def test_missing_asset_wheel_names_the_extra(monkeypatch):
    real = assets.importlib.util.find_spec
    monkeypatch.setattr(assets.importlib.util, "find_spec", lambda n: None if n == "i2rt" else real(n))
    with pytest.raises(robots.MissingAssetWheel, match=r"pip install -e '\.\[yam\]'"):
        robots._load_cached.__wrapped__(str(robots.description_path("yam").resolve()))
    monkeypatch.setattr(assets.importlib.util, "find_spec", lambda n: None if n == "airo_models" else real(n))
    with pytest.raises(robots.MissingAssetWheel, match="airo-models"):
        robots._load_cached.__wrapped__(str(robots.description_path("franka_robotiq").resolve()))


def test_bad_description_field_is_named(tmp_path):
    src = robots.description_path("franka_umi").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(src.replace("flange_body", "flange_bodyy"))
    with pytest.raises(ValueError, match="flange_bodyy"):
        robots.load(str(bad))
