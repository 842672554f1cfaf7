"""The holding rule: its geometry, and held / not held / released in the simulator on every embodiment."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cloak_jax import robots, transforms as tf
from cloak_jax.sim import grasp, trials
from cloak_jax.sim.env import SimEnv


def test_width_across():
    R = tf.rot_z(np.pi / 4)
    box = (0.02, 0.03, 0.01)
    assert np.isclose(grasp.width_across("box", box, np.eye(3), np.array([1.0, 0, 0])), 0.04)
    # a box turned 45 deg is wider across its diagonal direction: 2 (hx + hy) / sqrt(2)
    assert np.isclose(grasp.width_across("box", box, R, np.array([1.0, 0, 0])), 2 * 0.05 / np.sqrt(2))
    assert np.isclose(grasp.width_across("sphere", (0.025,), R, np.array([0, 1.0, 0])), 0.05)
    # capsule along its local z: radius across, radius + half length along
    assert np.isclose(grasp.width_across("capsule", (0.01, 0.05), np.eye(3), np.array([1.0, 0, 0])), 0.02)
    assert np.isclose(grasp.width_across("capsule", (0.01, 0.05), np.eye(3), np.array([0, 0, 1.0])), 0.12)
    assert np.isclose(grasp.width_across("cylinder", (0.03, 0.04), np.eye(3), np.array([0, 1.0, 0])), 0.06)


def test_between_and_takes():
    tl, tr = np.array([0.0, 0.03, 0.1]), np.array([0.0, -0.03, 0.1])
    assert grasp.between(tl, tr, np.array([0.0, 0.0, 0.1]))
    assert grasp.between(tl, tr, np.array([0.02, 0.01, 0.1]))  # 2 cm off the line
    assert not grasp.between(tl, tr, np.array([0.03, 0.0, 0.1]))  # 3 cm off
    assert not grasp.between(tl, tr, np.array([0.0, 0.05, 0.1]))  # beyond a tip
    p = np.array([0.0, 0.0, 0.1])
    assert grasp.takes(tl, tr, 0.03, 0.055, p)  # gap 6 cm <= 5.5 + 1, commanded 3 cm < 5.5
    assert not grasp.takes(tl, tr, 0.06, 0.055, p)  # commanded open wider than the object
    assert not grasp.takes(tl, tr, 0.03, 0.045, p)  # tips not closed on it yet (6 > 4.5 + 1)
    assert grasp.releases(0.06, 0.055) and not grasp.releases(0.03, 0.055)
    cap = tf.make_T(tf.rot_y(np.pi / 2), [0.5, 0, 0.05])  # capsule axis along world x
    assert np.allclose(grasp.grasp_point("capsule", (0.01, 0.05), cap, np.array([0.53, 0.02, 0.1])), [0.53, 0, 0.05])
    assert np.allclose(grasp.grasp_point("capsule", (0.01, 0.05), cap, np.array([0.9, 0, 0.1])), [0.55, 0, 0.05])


def _cube_trial():
    tr = trials.make_trial("pick_place", 0, 1)  # a small cube (3.6 cm)
    assert tr["objects"][0]["kind"] == "small cube"
    return tr


def _put_between_tips(env: SimEnv, dx: float = 0.0, width: float = 0.036):
    """Move object 0 to the tip midpoint where the tips are `width` apart (+ dx across the tip
    line, horizontally), gravity off (the hand's tips move on curves as it closes)."""
    m, d = env.model, env.data
    g = env.g
    env.g = env.g_of_width(width)
    env._set_robot()
    mujoco.mj_kinematics(m, d)
    tl, tr = env.tips()
    env.g = g
    env._set_robot()
    m.opt.gravity[:] = 0
    a = m.jnt_qposadr[env._obj_jnt[0]]
    u = (tl - tr) / np.linalg.norm(tl - tr)
    off = np.cross(u, [0, 0, 1.0])
    d.qpos[a: a + 3] = 0.5 * (tl + tr) + dx * off / np.linalg.norm(off)
    # the cube's faces square to the tip line
    d.qpos[a + 3: a + 7] = tf.matrix_to_quat_wxyz(tf.rot_z(np.arctan2(u[1], u[0])))
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)


@pytest.mark.parametrize("name", robots.names())
def test_hold_rule_in_sim(name):
    emb = robots.load(name)
    env = SimEnv(emb, _cube_trial(), render=False)
    try:
        # the sim's tips are the embodiment's own (its model's sites, the base at its mount pose)
        m, d = emb.mj_model, mujoco.MjData(emb.mj_model)
        d.qpos[:] = env.qpos()
        mujoco.mj_kinematics(m, d)
        p = np.stack([d.site(s).xpos for s in emb.tip_sites])
        T = env.T_world_base
        assert np.allclose(p @ T[:3, :3].T + T[:3, 3], np.stack(env.tips()), atol=1e-6)
        q_open, q_closed = env.qpos(), np.asarray(emb.qpos(emb.arm_home(), 1.0), np.float64)
        # 1. not held: the cube 4 cm off the tip line, gripper commanded closed
        _put_between_tips(env, dx=0.04)
        for _ in range(6):
            env.step(q_closed)
        assert env.held == -1 and env.g > 0.99  # the fingers closed on nothing
        for _ in range(6):
            env.step(q_open)
        # 2. held: the cube between the tips; the fingers stop at its surface
        _put_between_tips(env)
        w = 2 * 0.018
        for _ in range(6):
            env.step(q_closed)
        assert env.held == 0
        gap = np.linalg.norm(np.subtract(*env.tips()))
        # the cube's extent along the tip line when taken (>= a face width; the hand's tip line is tilted)
        assert w - 1e-6 <= env._held_width < np.sqrt(3) * w and abs(gap - env._held_width) < 2e-3, gap
        env.model.opt.gravity[:] = [0, 0, -9.81]
        T_ee_obj = tf.invert_T(env.T_world_ee()) @ env.T_world_obj(0)
        arm = emb.arm_home().copy()
        arm[0] += 0.3  # the base joint turns: the cube goes with the hand, under gravity
        q_moved = np.asarray(emb.qpos(arm, 1.0), np.float64)
        for _ in range(6):
            env.step(q_moved)
        assert env.held == 0 and np.linalg.norm(env.T_world_ee()[:3, 3] - T[:3, 3]) > 0.05
        assert np.allclose(tf.invert_T(env.T_world_ee()) @ env.T_world_obj(0), T_ee_obj, atol=1e-6)
        # 3. released: the command opens, the cube falls
        z0 = env.snapshot().obj_pos[0, 2]
        env.step(np.asarray(emb.qpos(arm, 0.0), np.float64))
        assert env.held == -1
        for _ in range(3):
            env.step(np.asarray(emb.qpos(arm, 0.0), np.float64))
        assert env.snapshot().obj_pos[0, 2] < z0 - 0.05
        # 4. commanded to a width wider than the cube: never held
        _put_between_tips(env)
        g_wide = env.g_of_width(np.sqrt(3) * w + 0.005)  # wider than the cube along any line
        q_wide = np.asarray(emb.qpos(arm, g_wide), np.float64)
        for _ in range(6):
            env.step(q_wide)
        assert env.held == -1
    finally:
        env.close()


@pytest.mark.parametrize("name", robots.names())
def test_a_gripper_closing_in_one_step_still_stops_on_the_object(name, monkeypatch):
    """The rule is checked along the fingers' motion (`GRIP_SWEEP`), not only where a step ends:
    a gripper that closes fully in one step (GRIP_RATE = 1) takes the cube between its tips
    instead of closing past it."""
    from cloak_jax.sim import env as env_mod

    monkeypatch.setattr(env_mod, "GRIP_RATE", 1.0)
    emb = robots.load(name)
    env = SimEnv(emb, _cube_trial(), render=False)
    try:
        _put_between_tips(env)
        q_closed = np.asarray(emb.qpos(emb.arm_home(), 1.0), np.float64)
        env.step(q_closed)
        assert env.held == 0 and env.g < 0.99  # taken within the step (the gap within MARGIN of the cube)
        env.step(q_closed)  # and the fingers then stop at its surface
        assert env.held == 0 and abs(np.linalg.norm(np.subtract(*env.tips())) - env._held_width) < 2e-3
    finally:
        env.close()
