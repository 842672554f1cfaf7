"""cloak_jax.retarget: round trips, residuals against FK, gripper overwrite, limits, bad input.

Independent references: MuJoCo's mj_kinematics (tip positions, widths) and the embodiments' own
`qpos` mapping. One smooth 8-step source chunk is retargeted once per target (module fixture)
and shared by the tests, to keep compiles few on CPU.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

import _yam
from cloak_jax import retarget as rt
from cloak_jax import robots

H = 8
W_S2T = dataclasses.replace(rt.SRC2TRG, n_iters=60)
W_T2S = dataclasses.replace(rt.TRG2SRC, n_iters=60)


def _tips(emb, q):
    """Tip positions [..., 2, 3] from mujoco.mj_kinematics (independent of MJX)."""
    q = np.asarray(q, np.float64).reshape(-1, emb.nq)
    d = mujoco.MjData(emb.mj_model)
    out = []
    for qq in q:
        d.qpos[:] = qq
        mujoco.mj_kinematics(emb.mj_model, d)
        out.append([d.site_xpos[emb.mj_model.site(s).id].copy() for s in emb.tip_sites])
    return np.asarray(out)


def _source_chunk(src, amp=0.1):
    """A smooth source trajectory around home: H + 1 steps, gripper closing 0.2 -> 0.8.

    Joints move up to ~0.03 rad per step (DROID's 15 Hz actions at ~0.5 rad/s).
    """
    t = np.linspace(0.0, 0.5, H + 1)
    freq = np.array([0.5, 0.7, 0.3, 0.6, 0.4, 0.8, 0.5])
    arm = src.arm_home() + amp * np.sin(2 * np.pi * t[:, None] * freq + np.arange(7))
    return np.asarray(src.qpos(arm, 0.2 + 1.2 * t), np.float64)


@pytest.fixture(scope="module")
def src():
    return robots.load("franka_robotiq")


@pytest.fixture(scope="module", params=["franka_umi", "franka_hand"])
def trip(request, src):
    """src -> trg -> src on one chunk: q_src [H+1], q_trg [H], q_back [H] (numpy)."""
    trg = robots.load(request.param)
    q_src = _source_chunk(src)
    # the robot's current state: step 0 retargeted from a rough start with a generous budget
    rough = np.asarray(trg.qpos(src.arm_home(), 0.0))
    q_now = np.asarray(rt.src2trg(src, trg, q_src[:1], rough, weights=dataclasses.replace(W_S2T, n_iters=400)))[0]
    q_trg = np.asarray(rt.src2trg(src, trg, q_src[1:], q_now, weights=W_S2T))
    q_back = np.asarray(rt.trg2src(trg, src, q_trg, q_src[:-1], weights=W_T2S))
    return trg, q_src, q_now, q_trg, q_back


def test_round_trip_recovers_source_tips(src, trip):
    trg, q_src, _, q_trg, q_back = trip
    assert q_trg.shape == (H, trg.nq) and q_back.shape == (H, src.nq)
    err = np.linalg.norm(_tips(src, q_back) - _tips(src, q_src[1:]), axis=-1)
    assert err.max() < 2e-3, f"round trip source tips off by {1e3 * err.max():.2f} mm"


def test_src2trg_tips_land_on_source_tips_and_residuals_agree(src, trip):
    trg, q_src, _, q_trg, _ = trip
    err = np.linalg.norm(_tips(trg, q_trg) - _tips(src, q_src[1:]), axis=-1)  # (H, 2)
    assert np.median(err) < 1e-3 and err.max() < 2.5e-3
    r = rt.tip_residuals(src, q_src[1:], trg, q_trg)
    assert r.pos.shape == (H, 2) and r.rot.shape == (H, 2)
    np.testing.assert_allclose(np.asarray(r.pos), err, atol=2e-5)  # float32 FK vs float64
    assert np.all(np.asarray(r.rot) < np.radians(5.0))


def test_fingers_are_the_targets_own_mapping_at_the_matched_width(src, trip):
    trg, q_src, _, q_trg, _ = trip
    arm = q_trg[:, trg.arm_qadr]
    g_t = np.asarray([rt.g_of_q(rt.side(trg), q) for q in q_trg])
    np.testing.assert_allclose(q_trg, np.asarray(trg.qpos(arm, g_t)), atol=1e-6)  # fingers = qpos(arm, g)
    w_src = np.linalg.norm(np.diff(_tips(src, q_src[1:]), axis=1)[:, 0], axis=-1)
    w_trg = np.linalg.norm(np.diff(_tips(trg, q_trg), axis=1)[:, 0], axis=-1)
    np.testing.assert_allclose(w_trg, w_src, atol=1e-3)  # table interpolation, 129 samples


def test_trg2src_gripper_is_analytic_from_tip_distance(src, trip):
    trg, q_src, _, q_trg, q_back = trip
    q_src_prev = q_src[:-1]
    w_trg = np.linalg.norm(np.diff(_tips(trg, q_trg), axis=1)[:, 0], axis=-1)
    w_back = np.linalg.norm(np.diff(_tips(src, q_back), axis=1)[:, 0], axis=-1)
    np.testing.assert_allclose(w_back, w_trg, atol=1e-3)
    g = np.asarray([rt.g_of_q(rt.side(src), q) for q in q_back])
    np.testing.assert_allclose(q_back, np.asarray(src.qpos(q_back[:, src.arm_qadr], g)), atol=1e-6)
    # Off the opening mapping (a finger stalled on an object): still the measured tip distance.
    rng = np.random.default_rng(0)
    m, fingers = trg.mj_model, np.setdiff1d(np.arange(trg.nq), trg.arm_qadr)
    q_off = q_trg.copy()
    q_off[:, fingers] = rng.uniform(m.jnt_range[fingers, 0], m.jnt_range[fingers, 1], (H, len(fingers)))
    w_off = np.linalg.norm(np.diff(_tips(trg, q_off), axis=1)[:, 0], axis=-1)
    q_src_off = np.asarray(rt.trg2src(trg, src, q_off, q_src_prev, weights=W_T2S))
    w_src = np.linalg.norm(np.diff(_tips(src, q_src_off), axis=1)[:, 0], axis=-1)
    widths = np.asarray(rt.side(src).width)
    np.testing.assert_allclose(w_src, np.clip(w_off, widths.min(), widths.max()), atol=1e-3)


def test_another_arm_retargets_through_its_mount(src):
    """The YAM is another arm: its tips reach the source's only with its base placed
    (`mount_at_home`); errors measured with MuJoCo's FK, the mount applied by hand. Needs the YAM
    (the only other arm): skips without the `yam` extra."""
    trg = _yam.load("yam")
    T = rt.mount_at_home(src, trg)
    assert np.allclose(T[2, :3], [0, 0, 1]) and np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3))  # upright, rigid
    home_s, home_t = src.qpos(src.arm_home(), 0.0), trg.qpos(trg.arm_home(), 0.0)
    mid = lambda tips: tips.mean(axis=-2)  # noqa: E731
    to_src = lambda p: p @ T[:3, :3].T + T[:3, 3]  # noqa: E731  target base coordinates -> source base
    np.testing.assert_allclose(to_src(mid(_tips(trg, home_t))), mid(_tips(src, home_s)), atol=1e-6)
    q_src = _source_chunk(src)
    errs = {}
    for name, TT in (("same base", None), ("mount", T)):
        q_now = np.asarray(rt.src2trg(src, trg, q_src[:1], home_t, weights=dataclasses.replace(W_S2T, n_iters=400),
                                      T_src_trg=TT))[0]
        q_trg = np.asarray(rt.src2trg(src, trg, q_src[1:], q_now, weights=W_S2T, T_src_trg=TT))
        p_trg = _tips(trg, q_trg) if TT is None else to_src(_tips(trg, q_trg))
        errs[name] = np.linalg.norm(p_trg - _tips(src, q_src[1:]), axis=-1)
    assert errs["same base"].max() > 0.03, "on the source's base the YAM cannot reach these tips"
    assert errs["mount"].max() < 5e-3, f"mounted YAM tips off by {1e3 * errs['mount'].max():.2f} mm"
    r = rt.tip_residuals(src, q_src[1:], trg, q_trg, T_a_b=T)
    np.testing.assert_allclose(np.asarray(r.pos), errs["mount"], atol=2e-5)
    q_back = np.asarray(rt.trg2src(trg, src, q_trg, q_src[:-1], weights=W_T2S, T_src_trg=T))
    assert np.linalg.norm(_tips(src, q_back) - _tips(src, q_src[1:]), axis=-1).max() < 6e-3
    with pytest.raises(ValueError, match="not a rigid transform"):
        rt.src2trg(src, trg, q_src[1:], q_now, T_src_trg=2 * np.eye(4))
    with pytest.raises(ValueError, match="4x4 pose"):
        rt.trg2src(trg, src, q_trg[0], q_src[0], T_src_trg=np.eye(3))


@pytest.mark.parametrize("name", ["franka_robotiq", "franka_umi", "franka_hand", "yam"])
def test_g_of_q_inverts_qpos(name):
    emb = _yam.load(name)
    g = np.linspace(0.0, 1.0, 7)
    q = np.asarray(emb.qpos(np.tile(emb.arm_home(), (7, 1)), g))
    s = rt.side(emb)
    np.testing.assert_allclose([float(rt.g_of_q(s, qq)) for qq in q], g, atol=1e-6)
    # the width table is the tip distance from FK
    w = np.linalg.norm(np.diff(_tips(emb, q), axis=1)[:, 0], axis=-1)
    np.testing.assert_allclose(np.asarray(rt.width_of_g(s, g)), w, atol=1e-4)


def test_grip_g_passes_g_through_and_batches(src):
    """grip="g": target g == source g; a batch of 2 chunks == each chunk alone; limits hold."""
    trg = robots.load("franka_umi")
    q_src = _source_chunk(src)[1:]
    q_now = np.asarray(trg.qpos(src.arm_home(), 0.0))
    w = dataclasses.replace(W_S2T, n_iters=10)
    q_b = np.asarray(rt.src2trg(src, trg, np.stack([q_src, q_src[::-1]]), np.stack([q_now, q_now]), weights=w, grip="g"))
    assert q_b.shape == (2, H, trg.nq)
    q_1 = np.asarray(rt.src2trg(src, trg, q_src[::-1], q_now, weights=w, grip="g"))
    np.testing.assert_allclose(q_b[1], q_1, atol=1e-5)
    g_src = [float(rt.g_of_q(rt.side(src), q)) for q in q_src]
    g_trg = [float(rt.g_of_q(rt.side(trg), q)) for q in q_b[0]]
    np.testing.assert_allclose(g_trg, g_src, atol=1e-6)
    m = trg.mj_model
    assert np.all(q_b >= m.jnt_range[:, 0] - 1e-6) and np.all(q_b <= m.jnt_range[:, 1] + 1e-6)


def test_unreachable_chunk_is_best_effort_within_limits(src):
    """Franka stretched forward, beyond the target's reach (a Franka whose base sits 0.5 m behind
    the source's): finite, in limits, residual reported."""
    trg = robots.load("franka_hand")
    T = np.eye(4)
    T[0, 3] = -0.5  # the target's base in the source's base frame: the tips are ~1.2 m away
    # the whole H-step chunk at the trip fixture's weights: the compiled solve of
    # trip[franka_hand]'s chunk (the base offset is an argument of it, not a static option)
    q_src = _source_chunk(src, amp=0.0)[1:]
    q_src[:, 1] = 1.7  # panda_joint2 near its limit: the arm stretched forward
    q_src[:, 3] = -0.1
    q_now = np.asarray(trg.qpos(trg.arm_home(), 0.0))
    q = np.asarray(rt.src2trg(src, trg, q_src, q_now, weights=W_S2T, T_src_trg=T))
    assert np.all(np.isfinite(q))
    m = trg.mj_model
    assert np.all(q >= m.jnt_range[:, 0] - 1e-6) and np.all(q <= m.jnt_range[:, 1] + 1e-6)
    r = rt.tip_residuals(src, q_src, trg, q, T_a_b=T)
    err = np.linalg.norm(_tips(trg, q) + T[:3, 3] - _tips(src, q_src), axis=-1)  # target tips in the source's base
    np.testing.assert_allclose(np.asarray(r.pos), err, atol=1e-4)
    assert float(np.min(err)) > 0.02  # it did not pretend to reach


# ----------------------------------------------------------------------------- bad input


class _OneTip:
    """An embodiment-like object with a single tip (stands in for a robot without [tips] pair)."""


def test_an_explicit_device_solves_there_and_the_same():
    """device= on a device other than the default (a second host device here, the host CPU beside a
    GPU in use): the solve's output lives there and equals the default device's. A subprocess,
    because the second device must exist before jax starts."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).parents[1]
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": os.pathsep.join([str(root)] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    script = Path(__file__).with_name("retarget_device_run.py")
    proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=900, cwd=root)
    assert proc.returncode == 0 and "RESULT ok" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-3000:]


def test_bad_input_errors(src):
    trg = robots.load("franka_umi")
    q_src = _source_chunk(src)[1:]
    q_now = np.asarray(trg.qpos(trg.arm_home(), 0.0))
    one_tip = robots.load("franka_umi")
    import copy

    one_tip = copy.copy(one_tip)
    one_tip.tip_sites = ("tip_left",)
    with pytest.raises(ValueError, match="exactly two tip sites"):
        rt.src2trg(src, one_tip, q_src, q_now)
    bad_name = copy.copy(trg)
    bad_name.tip_sites = ("tip_left", "nope")
    with pytest.raises(ValueError, match="missing in the model"):
        rt.trg2src(bad_name, src, q_now, q_src[0])
    with pytest.raises(ValueError, match=r"\[\*b, H, 13\]"):
        rt.src2trg(src, trg, q_src[:, :9], q_now)  # a chunk of the wrong joint dimension
    with pytest.raises(ValueError, match="nq|9"):
        rt.src2trg(src, trg, q_src, q_now[:7])
    with pytest.raises(ValueError, match="a chunk of H steps"):
        rt.src2trg(src, trg, q_src[0], q_now)
    nan = q_src.copy()
    nan[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        rt.src2trg(src, trg, nan, q_now)
    with pytest.raises(ValueError, match="NaN"):
        rt.trg2src(trg, src, np.full(trg.nq, np.nan), q_src[0])
    with pytest.raises(ValueError, match="batch shapes differ"):
        rt.src2trg(src, trg, q_src, np.stack([q_now, q_now]))
    with pytest.raises(ValueError, match="grip must be"):
        rt.src2trg(src, trg, q_src, q_now, grip="width_m")
    with pytest.raises(TypeError, match="Embodiment"):
        rt.src2trg("franka_robotiq", trg, q_src, q_now)
    with pytest.raises(ValueError, match="no such platform"):
        rt.trg2src(trg, src, q_now, q_src[0], device="tpu")
