"""The scripted expert: tip-midpoint waypoints per task, solved by `cloak_jax.ik`, joined by min-jerk joint motion.

The expert plans on the source robot (Franka + Robotiq) from the simulator's initial state of a
trial; the synthetic dataset and the oracle policy both use it:

  * waypoints: the tip midpoint (+ gripper opening) above the grasp, at the grasp, closing,
    lifting, over the place location, lowering, opening, retreating; for the towel the hem's arc
    about the hinge instead of the carry (`plan`);
  * gripper: commanded fully open (g = 0) or fully closed (g = `CLOSED`), as DROID's operators
    mostly command it (and openpi's DROID client enforces, binarizing at 0.5); closed on an object
    the fingers stall on its surface (`cloak_jax.sim.env`), so the waypoints' IK uses the finger
    geometry at that stall, g_of_width(object width). A policy's noisy closed command (say 0.7)
    then still holds: the object is released only once the command opens the tips to its width;
  * orientation: the home pose's gripper-down flange turned about z so that the jaws close across
    the object (a box's face, across a marker's or the hem's axis; cylinders and balls keep it);
  * every waypoint is solved from the home pose by `cloak_jax.ik` (all at once, one vmapped
    call; ~10 s of compilation once per process on a CPU), then joined by min-jerk joint
    interpolation slow enough that no joint exceeds `PLAN_SPEED` (below the simulator's limit).
"""

from __future__ import annotations

import functools

import jax
import mujoco
import numpy as np

from cloak_jax import ik, transforms as tf
from cloak_jax.robots import Embodiment

# cloak_jax.ik iterations per waypoint (float32; tip error median 0.5 mm, max 1.4 mm, 160 random waypoints)
IK_ITERS = 100
FPS = 15.0
PLAN_SPEED = 1.2  # rad/s, the plan's peak joint speed (the simulator allows sim.env.ARM_SPEED)


def flange_and_tips(emb: Embodiment, arm: np.ndarray, g: float) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_flange [4, 4], tip midpoint [3]) by MuJoCo's kinematics on the embodiment's model."""
    m = emb.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(emb.qpos(arm, g))
    mujoco.mj_kinematics(m, d)
    b = m.body(emb.ee_body).id
    mid = 0.5 * (d.site(emb.tip_sites[0]).xpos + d.site(emb.tip_sites[1]).xpos)
    return tf.make_T(d.xmat[b].reshape(3, 3), d.xpos[b]), mid.copy()


@functools.lru_cache(maxsize=4)
def _ik_problem(emb: Embodiment):
    """`cloak_jax.ik` set-up for the flange pose (float32) and its batched, jitted solve."""
    m = emb.mj_model
    kn = ik.kin(m, [("body", emb.ee_body)])
    posture = np.zeros(m.nv)
    posture[emb.arm_qadr] = 1e-2  # weak pull to the home pose (picks the redundant DOF)
    posture[emb.gripper_qadr] = 1.0  # fingers: not part of the task, kept where they are
    p = ik.params(1, m.nv, frame_cost=1.0, lm_damping=1e-3, posture_cost=posture, damping_cost=0.0, damping=1e-6)
    solve = jax.jit(jax.vmap(functools.partial(ik.solve, n_iters=IK_ITERS), in_axes=(None, None, 0, 0)))
    return kn, ik.cast(p, np.float32), solve


def solve_waypoints(emb: Embodiment, arm_home: np.ndarray, mids: np.ndarray, gs: np.ndarray,
                    R: np.ndarray) -> np.ndarray:
    """Arm joints [k, na] putting the tip midpoint at mids [k, 3] (gripper at gs [k]) with flange
    rotation R [3, 3] (one for all, or [k, 3, 3]), by `cloak_jax.ik` (all k at once, each from home)."""
    kn, p, solve = _ik_problem(emb)
    R = np.broadcast_to(np.asarray(R, np.float64), (len(mids), 3, 3))
    pos, q0 = [], []
    for mid, g, Rk in zip(mids, gs, R):  # the flange target: the tip midpoint's offset in the flange frame
        T_f, m0 = flange_and_tips(emb, arm_home, float(g))
        pos.append(mid - Rk @ (T_f[:3, :3].T @ (m0 - T_f[:3, 3])))
        q0.append(np.asarray(emb.qpos(arm_home, float(g))))
    q0 = np.asarray(q0, np.float32)
    rot = np.asarray(R, np.float32)[:, None]
    t = ik.Targets(pos=np.asarray(pos, np.float32)[:, None], rot=rot, q_posture=q0)
    q = np.asarray(solve(kn, p, t, q0), np.float64)
    return q[:, emb.arm_qadr]


def min_jerk(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """n points from a (excluded) to b (included) along the min-jerk profile, [n, d]."""
    s = np.arange(1, n + 1) / n
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    return a + s[:, None] * (b - a)


def segment_frames(a: np.ndarray, b: np.ndarray, n_min: int, speed: float = PLAN_SPEED) -> int:
    """Frames for a min-jerk move a -> b whose peak joint speed (1.875 x mean) stays <= speed."""
    return max(int(n_min), int(np.ceil(1.875 * np.max(np.abs(b - a)) * FPS / speed)))


def jaw_yaw(jaw_xy: np.ndarray, yaw_obj: float, period: float | None, offset: float = 0.0) -> float:
    """The turn about z (rad, |.| <= period / 2) bringing the jaw line (xy direction) onto the
    object's closing direction yaw_obj + offset (mod period); 0 for round objects (period None)."""
    if period is None:
        return 0.0
    phi0 = np.arctan2(jaw_xy[1], jaw_xy[0])
    d = (yaw_obj + offset - phi0) % period
    return float(d - period if d > period / 2 else d)


def join(start: np.ndarray, ways: list[tuple[np.ndarray, int]]) -> np.ndarray:
    """A dense [n, d] trajectory from start through each (point, minimum frames) by min-jerk moves."""
    traj = [np.asarray(start, np.float64)]
    for w, n_min in ways:
        w = np.asarray(w, np.float64)
        if n_min < 0:  # hold in place for -n_min frames
            traj.extend([traj[-1]] * (-n_min))
            continue
        traj.extend(min_jerk(traj[-1], w, segment_frames(traj[-1][:-1], w[:-1], n_min)))
    return np.asarray(traj)


__all__ = ["FPS", "IK_ITERS", "PLAN_SPEED", "flange_and_tips", "jaw_yaw", "join", "min_jerk", "segment_frames",
           "solve_waypoints"]


# ----------------------------------------------------------------------------- task plans

HOVER = 0.10  # m, above the grasp before descending
CLOSED = 1.0  # the commanded gripper while holding (the fingers stall on the object)
TOWEL_RELEASE = {"fold": np.deg2rad(155.0), "unfold": np.deg2rad(20.0)}  # hinge angle where the expert lets go


def _down_rotation(src: Embodiment) -> tuple[np.ndarray, np.ndarray]:
    """(R_world_flange at home, jaw line xy direction at home) of the source."""
    m, d = src.mj_model, mujoco.MjData(src.mj_model)
    d.qpos[:] = np.asarray(src.qpos(src.arm_home(), 0.0))
    mujoco.mj_kinematics(m, d)
    jaw = d.site(src.tip_sites[0]).xpos - d.site(src.tip_sites[1]).xpos
    return d.xmat[m.body(src.ee_body).id].reshape(3, 3).copy(), jaw[:2] / np.linalg.norm(jaw[:2])


def task_waypoints(src: Embodiment, trial: dict, world: dict) -> tuple[np.ndarray, list]:
    """(flange rotation R [3, 3], [(tip midpoint [3], g, min frames)]) of the expert for `trial`.

    g: the finger opening the waypoint's IK assumes: 0 (open) or, holding, the stall opening
    g_of_width(object width); `plan` commands `CLOSED` wherever g > 0.

    world: the simulator's state at the start: "T_obj" (list of [4, 4] object poses), and for the
    towel "hinge" (point [3]), "R_towel" [3, 3] (base panel frame), "hem" [3].
    """
    from cloak_jax import retarget  # the source's width(g) table
    from cloak_jax import scene
    from cloak_jax.sim import grasp

    side = retarget.side(src)
    width, g_grid = np.asarray(side.width), np.asarray(side.g_grid)
    g_of_w = lambda w: float(np.interp(w, width[::-1], g_grid[::-1]))  # noqa: E731
    R_home, jaw0 = _down_rotation(src)
    task = trial["task"]
    if task == "fold":
        t = trial["towel"]
        R_t = np.asarray(world["R_towel"])
        axis = R_t[:, 0]  # the hem runs along the base panel's x
        dyaw = jaw_yaw(jaw0, float(np.arctan2(axis[1], axis[0])), np.pi, np.pi / 2)
        R = tf.rot_z(dyaw) @ R_home
        w = 2 * scene.Towel.hem_radius  # across the hem's axis
        g_c = g_of_w(w)  # where the fingers stall on it
        hy, th, r = t["half"][1], scene.Towel.thickness, scene.Towel.hem_radius
        off = np.array([0.0, -(2 * hy - r), -th])  # the hem centre in the flap frame

        def hem_at(a):
            return np.asarray(world["hinge"]) + R_t @ (tf.rot_x(-a) @ off)

        a0, a1 = float(world["angle"]), TOWEL_RELEASE[trial["fold"]]
        p0 = np.asarray(world["hem"])
        ways = [(p0 + [0, 0, HOVER], 0.0, 10), (p0, 0.0, 8), (p0, g_c, 5), (p0, g_c, -3)]
        for a in np.linspace(a0, a1, 9)[1:]:
            ways.append((hem_at(a), g_c, 4))
        end = ways[-1][0]
        ways += [(end, 0.0, 5), (end + [0, 0, HOVER], 0.0, 8), (end + [0, 0, HOVER], 0.0, -10)]
        return R, ways

    i = trial["target"]
    o = trial["objects"][i]
    T_o = np.asarray(world["T_obj"][i])
    shape = o["shape"]
    if shape == "box":
        x = T_o[:3, 0]
        dyaw = jaw_yaw(jaw0, float(np.arctan2(x[1], x[0])), np.pi / 2)
    elif shape == "capsule":
        a = T_o[:3, 2]
        dyaw = jaw_yaw(jaw0, float(np.arctan2(a[1], a[0])), np.pi, np.pi / 2)
    else:
        dyaw = 0.0
    R = tf.rot_z(dyaw) @ R_home
    u = np.r_[tf.rot_z(dyaw)[:2, :2] @ jaw0, 0.0]
    w = grasp.width_across(shape, o["size"], T_o[:3, :3], u)
    g_c = g_of_w(w)  # where the fingers stall on it
    hh = o["half_height"]
    p = T_o[:3, 3]
    grasp_p = p + [0, 0, 0.25 * hh]
    c = trial.get("container")
    rim = scene.TABLE_Z + (c["height"] if c else 0.0)
    carry_z = max(grasp_p[2] + 0.12, rim + 1.25 * hh + 0.06)
    if task == "pick_place":
        place = np.r_[c["pos"], scene.TABLE_Z + 0.008 + 1.25 * hh + 0.02]
    elif task == "remove":
        place = np.r_[trial["place_at"], scene.TABLE_Z + 1.25 * hh + 0.015]
    else:  # move: beside the target, on the side the object comes from
        if trial["place_ref"] == "container":
            ref, r_ref = np.asarray(c["pos"]), c["radius"] + 0.012
        else:
            j = int(trial["place_ref"])
            ref, r_ref = np.asarray(world["T_obj"][j])[:2, 3], trial["objects"][j]["half_width"]
        d = p[:2] - ref
        place = np.r_[ref + (r_ref + o["half_width"] + 0.04) * d / np.linalg.norm(d), scene.TABLE_Z + 1.25 * hh + 0.015]
    above = max(HOVER, rim + 1.25 * hh + 0.05 - grasp_p[2])
    ways = [(grasp_p + [0, 0, above], 0.0, 10), (grasp_p, 0.0, 8), (grasp_p, g_c, 5), (grasp_p, g_c, -3),
            (np.r_[grasp_p[:2], carry_z], g_c, 8), (np.r_[place[:2], carry_z], g_c, 12), (place, g_c, 8),
            (place, 0.0, 5), (place + [0, 0, HOVER], 0.0, 8), (place + [0, 0, HOVER], 0.0, -10)]
    return R, ways


def plan(src: Embodiment, trial: dict, world: dict, arm0: np.ndarray) -> np.ndarray:
    """The expert's dense 15 Hz source trajectory [n, na + 1] (arm joints + g) from arm0 (g = 0)."""
    R, ways = task_waypoints(src, trial, world)
    solve = [k for k, w in enumerate(ways) if w[2] >= 0]
    arms = solve_waypoints(src, src.arm_home(), np.array([ways[k][0] for k in solve]),
                           np.array([ways[k][1] for k in solve]), R)
    points = []
    it = iter(arms)
    for mid, g, n in ways:  # the command: open, or closed (the fingers stall at the IK's g)
        points.append((np.r_[next(it), CLOSED if g > 0 else 0.0], n) if n >= 0 else (None, n))
    return join(np.r_[arm0, 0.0], points)
