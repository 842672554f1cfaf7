"""`SimEnv`: one trial's tabletop scene around one embodiment, stepped at 15 Hz with physics, the holding rule and two cameras.

World frame = the source robot's base frame. The Franka-arm embodiments stand at the origin;
another arm (the YAM) stands at `mount_pose(emb)`, the pose `Policy(T_src_trg=...)` needs.

Control (`step(q_target)`, one 15 Hz step; kinematic tracking, documented limits):
  * q_target: the embodiment's full target qpos [nq] (a `Policy` action). Arm joints are
    clipped to their limits, then move at most `ARM_SPEED` / 15 rad per step towards it; the
    gripper command g_cmd is read from the finger joints (`retarget.g_of_q`) and the fingers
    follow at most `GRIP_RATE` in g per step (their coupling from `Embodiment.qpos`).
  * holding (`cloak_jax.sim.grasp`): the one rule on the embodiment's own tips and g_cmd,
    checked along a closing gripper's motion every `GRIP_SWEEP` in g (the fingers stop at the
    first object they close on, however fast the gripper closes).
  * physics: `SUBSTEPS` MuJoCo steps per control step; objects are free bodies under gravity
    colliding with the table, containers, the towel and each other; the robot and a held object
    are set kinematically (the robot has no collision geometry: it never pushes objects).
Observation (`observe()`): the wrist camera (the embodiment's nominal `T_ee_cam` and K) and the
exterior camera, both 180 x 320 uint8 rendered by MuJoCo, the robot's qpos [nq], the prompt, and
``"sim"``: this env (privileged; only the oracle reads it).
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from cloak_jax import retarget, robots, scene, transforms as tf
from cloak_jax.mj_render import clip_planes, set_scene_camera
from cloak_jax.robots import Embodiment, compose
from cloak_jax.sim import grasp
from cloak_jax.sim.tasks import Snapshot

FPS = 15.0  # control rate, Hz
DT = 1.0 / FPS
SUBSTEPS = 16  # MuJoCo steps per control step (4.2 ms each)
ARM_SPEED = 2.0  # rad/s, every arm joint (about the Franka's and YAM's rated joint speeds)
GRIP_RATE = 0.2  # g per step: open -> closed in 5 steps (0.33 s)
GRIP_SWEEP = 0.02  # g, the resolution at which a closing gripper is checked for an object to stop on
MAX_STEPS = 900  # 60 s at 15 Hz
YAM_HOME_MID = (0.45, 0.0, 0.20)  # where another arm's home tip midpoint sits (world, m)


@functools.lru_cache(maxsize=None)
def mount_pose(emb: Embodiment) -> np.ndarray:
    """T_world_base [4, 4] of `emb` in the simulator (world = the source's base frame).

    The identity for an end-effector on the source's arm. Another arm: `retarget.mount_at_home`
    (its home grasp frame turned onto the source's), then moved so its home tip midpoint sits at
    `YAM_HOME_MID` — above the workspace's near edge, low enough that the whole workspace is in
    the YAM's reach (the source's home, 0.46 m up, is not). Pass it as `Policy(T_src_trg=...)`.
    """
    src = robots.load(robots.SOURCE)
    if tuple(emb.arm_joints) == tuple(src.arm_joints):
        return np.eye(4)
    T = retarget.mount_at_home(src, emb)
    m, d = emb.mj_model, mujoco.MjData(emb.mj_model)
    d.qpos[:] = np.asarray(emb.qpos(emb.arm_home(), 0.0))
    mujoco.mj_kinematics(m, d)
    mid = T[:3, :3] @ (0.5 * (d.site(emb.tip_sites[0]).xpos + d.site(emb.tip_sites[1]).xpos)) + T[:3, 3]
    T = T.copy()
    T[:3, 3] += np.asarray(YAM_HOME_MID) - mid
    return T


def build_model(emb: Embodiment, trial: dict) -> mujoco.MjModel:
    """The trial's scene around `emb` (compiled; robot joints first, then objects, towel)."""
    rng = np.random.default_rng(trial["scene_seed"])
    spec = compose(emb.desc)
    scene.mount(spec, mount_pose(emb))
    scene.add_table(spec, rng)
    scene.collide_table(spec)
    scene.add_lights(spec, rng)
    for i, o in enumerate(trial["objects"]):
        scene.add_object(spec, f"object{i}", scene.Obj(o["shape"], tuple(o["size"]), tuple(o["pos"]), o["yaw"],
                                                       tuple(o["rgba"])))
    c = trial.get("container")
    if c is not None:
        scene.add_container(spec, "container", scene.Container(c["kind"], tuple(c["pos"]), c["radius"], c["height"],
                                                               tuple(c["rgba"])))
    t = trial.get("towel")
    if t is not None:
        scene.add_towel(spec, "towel", scene.Towel(tuple(t["pos"]), t["yaw"], tuple(t["half"]), t["angle"],
                                                   tuple(t["rgba"])))
    spec.option.timestep = DT / SUBSTEPS
    spec.option.noslip_iterations = 0
    model = spec.compile()
    model.eq_active0[:] = 0  # the robot's finger couplings: filled kinematically (Embodiment.qpos)
    return scene.finish(model)


class SimEnv:
    """One trial on one embodiment (module docstring). `reset()` -> observation; `step(q)`; `close()`."""

    def __init__(self, emb: Embodiment, trial: dict, render: bool = True, T_ee_cam: np.ndarray | None = None):
        """render: make the renderer (False: no images, e.g. for tests). T_ee_cam: the wrist camera's
        pose in the flange frame (default the description's nominal one; data generation perturbs it)."""
        self.emb, self.trial = emb, trial
        self.model = build_model(emb, trial)
        m = self.model
        if not np.array_equal(m.jnt_qposadr[[m.joint(j).id for j in emb.arm_joints]], emb.arm_qadr):
            raise RuntimeError("scene model: the robot's joints must come first")
        self.data = mujoco.MjData(m)
        self.side = retarget.side(emb)
        self._width = np.asarray(self.side.width, np.float64)  # tip gap (m) on the g grid, falling
        self._g_grid = np.asarray(self.side.g_grid, np.float64)
        self._ga, self._gb = np.asarray(self.side.g_a, np.float64), np.asarray(self.side.g_b, np.float64)
        grid = np.linspace(0.0, 1.0, 257)
        self._finger_grid, self._finger_tab = grid, np.asarray(emb.gripper_q(grid), np.float64)  # [257, ng]
        self._tips = [m.site(s).id for s in emb.tip_sites]
        self._ee = m.body(emb.ee_body).id
        self._objs = [m.body(f"object{i}").id for i in range(len(trial["objects"]))]
        self._obj_jnt = [m.joint(f"object{i}_free").id for i in range(len(trial["objects"]))]
        self.has_towel = trial.get("towel") is not None
        if self.has_towel:
            self._hinge = m.joint("towel_hinge").id
            self._hem = m.geom("towel_hem").id
        self.T_world_base = mount_pose(emb)
        self.T_ee_cam = emb.wrist_camera.T_ee_cam if T_ee_cam is None else np.asarray(T_ee_cam, np.float64)
        self.K_wrist = emb.wrist_camera.K(scene.HEIGHT, scene.WIDTH)
        self.T_world_ext, self.K_ext = scene.exterior_camera(np.random.default_rng([trial["scene_seed"], 1]))
        self.renderer = mujoco.Renderer(m, scene.HEIGHT, scene.WIDTH) if render else None
        self._clip = clip_planes(m)
        self.reset()

    # ------------------------------------------------------------------ gripper tables (numpy)

    def width_of_g(self, g: float) -> float:
        return float(np.interp(g, self._g_grid, self._width))

    def g_of_width(self, w: float) -> float:
        return float(np.interp(w, self._width[::-1], self._g_grid[::-1]))

    def g_of_q(self, q: np.ndarray) -> float:
        return float(np.clip(np.sum((q - self._ga) * self._gb) / np.sum(self._gb**2), 0.0, 1.0))

    def robot_qpos(self, arm: np.ndarray, g: float) -> np.ndarray:
        q = np.array(self.emb.qpos0)
        q[self.emb.arm_qadr] = arm
        q[self.emb.gripper_qadr] = [np.interp(g, self._finger_grid, col) for col in self._finger_tab.T]
        return q

    # ------------------------------------------------------------------ state

    def reset(self, arm: np.ndarray | None = None) -> dict:
        """Objects at the trial's poses, the robot at its home (or `arm`), gripper open."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if self.has_towel:
            d.qpos[m.jnt_qposadr[self._hinge]] = self.trial["towel"]["angle"]
        self.arm = np.array(self.emb.arm_home() if arm is None else arm, np.float64)
        self.g = 0.0
        self.g_cmd = 0.0
        self.held = -1  # index of the held object; len(objects) = the towel's hem
        self._T_ee_obj = None
        self._held_width = 0.0
        self.t = 0
        self._set_robot()
        mujoco.mj_forward(m, d)
        for _ in range(5):  # let objects settle onto their supports
            self._physics()
        return self.observe()

    def _set_robot(self) -> None:
        nq = self.emb.nq
        self.data.qpos[:nq] = self.robot_qpos(self.arm, self.g)
        self.data.qvel[:nq] = 0.0  # hinge/slide robot joints: one DOF per qpos entry, first in the model

    def tips(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self._tips[0]].copy(), self.data.site_xpos[self._tips[1]].copy()

    def T_world_ee(self) -> np.ndarray:
        return tf.make_T(self.data.xmat[self._ee].reshape(3, 3), self.data.xpos[self._ee])

    def T_world_obj(self, i: int) -> np.ndarray:
        b = self._objs[i]
        return tf.make_T(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def hinge(self) -> tuple[float, float]:
        return (float(self.data.qpos[self.model.jnt_qposadr[self._hinge]]),
                float(self.data.qvel[self.model.jnt_dofadr[self._hinge]]))

    def snapshot(self) -> Snapshot:
        d, m = self.data, self.model
        n = len(self._objs)
        pos = np.array([d.xpos[b] for b in self._objs]).reshape(n, 3)
        speed = np.array([np.linalg.norm(d.qvel[m.jnt_dofadr[j]: m.jnt_dofadr[j] + 3]) for j in self._obj_jnt])
        tl, tr = self.tips()
        if self.has_towel:
            a, rate = self.hinge()
            return Snapshot(0.5 * (tl + tr), pos, speed, self.held, d.geom_xpos[self._hem].copy(), a, rate)
        return Snapshot(0.5 * (tl + tr), pos, speed.reshape(n), self.held)

    def world(self) -> dict:
        """The privileged state the expert plans from (`expert.task_waypoints`)."""
        w = {"T_obj": [self.T_world_obj(i) for i in range(len(self._objs))]}
        if self.has_towel:
            m, d = self.model, self.data
            flap, base = m.body("towel_flap").id, m.body("towel").id
            w.update(hinge=d.xpos[flap].copy(), R_towel=d.xmat[base].reshape(3, 3).copy(),
                     hem=d.geom_xpos[self._hem].copy(), angle=self.hinge()[0])
        return w

    # ------------------------------------------------------------------ holding

    def _candidates(self, tl, tr):
        """(index, grasp point, width across the tips) of every graspable thing."""
        u = (tl - tr) / max(np.linalg.norm(tl - tr), 1e-9)
        mid = 0.5 * (tl + tr)
        for i, o in enumerate(self.trial["objects"]):
            T = self.T_world_obj(i)
            p = grasp.grasp_point(o["shape"], o["size"], T, mid)
            yield i, p, grasp.width_across(o["shape"], o["size"], T[:3, :3], u)
        if self.has_towel:
            d = self.data
            R = d.geom_xmat[self._hem].reshape(3, 3)
            T = tf.make_T(R, d.geom_xpos[self._hem])
            size = self.model.geom_size[self._hem]
            yield len(self._objs), grasp.grasp_point("capsule", size, T, mid), grasp.width_across("capsule", size, R, u)

    def _update_hold(self) -> None:
        tl, tr = self.tips()
        w_cmd = self.width_of_g(self.g_cmd)
        if self.held >= 0 and grasp.releases(w_cmd, self._held_width):
            self.held, self._T_ee_obj = -1, None
        if self.held < 0:
            mid = 0.5 * (tl + tr)
            best = None
            for i, p, w in self._candidates(tl, tr):
                if grasp.takes(tl, tr, w_cmd, w, p):
                    dist = np.linalg.norm(p - mid)
                    if best is None or dist < best[0]:
                        best = (dist, i, w)
            if best is not None:
                _, self.held, self._held_width = best
                if self.held < len(self._objs):
                    self._T_ee_obj = tf.invert_T(self.T_world_ee()) @ self.T_world_obj(self.held)
        if self.held >= 0:  # the fingers stall on the object's surface
            self.g = min(self.g, self.g_of_width(self._held_width))

    def _pin_held(self) -> None:
        """Move the held object with the end-effector (the hem: the flap turns towards the tip midpoint)."""
        m, d = self.model, self.data
        if self.held < 0:
            return
        if self.held < len(self._objs):
            T = self.T_world_ee() @ self._T_ee_obj
            j = self._obj_jnt[self.held]
            a, v = m.jnt_qposadr[j], m.jnt_dofadr[j]
            d.qpos[a: a + 3] = T[:3, 3]
            d.qpos[a + 3: a + 7] = tf.matrix_to_quat_wxyz(T[:3, :3])
            d.qvel[v: v + 6] = 0.0
            return
        # towel: the hinge angle that points the flap at the tip midpoint (in the plane across the hinge)
        flap = m.body("towel_flap").id
        R_base = d.xmat[m.body("towel").id].reshape(3, 3)
        tl, tr = self.tips()
        v_local = R_base.T @ (0.5 * (tl + tr) - d.xpos[flap])
        ang = float(np.clip(np.arctan2(v_local[2], -v_local[1]), 0.0, m.jnt_range[self._hinge, 1]))
        d.qpos[m.jnt_qposadr[self._hinge]] = ang
        d.qvel[m.jnt_dofadr[self._hinge]] = 0.0

    # ------------------------------------------------------------------ stepping

    def _physics(self) -> None:
        m, d = self.model, self.data
        nq = self.emb.nq
        q_robot = d.qpos[:nq].copy()
        for _ in range(SUBSTEPS):
            self._pin_held()
            mujoco.mj_step(m, d)
            d.qpos[:nq] = q_robot
            d.qvel[:nq] = 0.0
        self._pin_held()
        mujoco.mj_kinematics(m, d)

    def step(self, q_target: np.ndarray) -> Snapshot:
        """One 15 Hz control step towards the full target qpos [nq] (module docstring)."""
        q_target = np.asarray(q_target, np.float64)
        if q_target.shape != (self.emb.nq,) or not np.all(np.isfinite(q_target)):
            raise ValueError(f"SimEnv.step: q_target must be a finite [{self.emb.nq}] qpos of {self.emb.name}, "
                             f"got {q_target.shape}")
        lo, hi = self.emb.arm_range[:, 0], self.emb.arm_range[:, 1]
        arm_t = np.clip(q_target[self.emb.arm_qadr], lo, hi)
        self.arm = self.arm + np.clip(arm_t - self.arm, -ARM_SPEED * DT, ARM_SPEED * DT)
        self.g_cmd = self.g_of_q(q_target)
        g1 = self.g + float(np.clip(self.g_cmd - self.g, -GRIP_RATE, GRIP_RATE))
        # closing on nothing held: sweep the fingers' motion so that they stop at the first object
        # they close on (a fast gripper, e.g. the hand, would otherwise close past a thin object
        # between one step's check and the next); otherwise one check at the step's end
        n = int(np.ceil((g1 - self.g) / GRIP_SWEEP)) if self.held < 0 and g1 > self.g else 1
        for g in np.linspace(self.g, g1, n + 1)[1:]:
            self.g = float(g)
            self._set_robot()
            mujoco.mj_kinematics(self.model, self.data)
            self._update_hold()
            if self.held >= 0:
                break
        self._set_robot()
        mujoco.mj_kinematics(self.model, self.data)
        self._physics()
        self.t += 1
        return self.snapshot()

    # ------------------------------------------------------------------ observation

    def qpos(self) -> np.ndarray:
        return self.data.qpos[: self.emb.nq].copy()

    def render(self, T_world_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
        r = self.renderer
        if r is None:
            raise RuntimeError("this SimEnv was made with render=False")
        r.update_scene(self.data, camera=-1)
        set_scene_camera(r.scene, T_world_cam, K, scene.HEIGHT, scene.WIDTH, *self._clip)
        return r.render().copy()

    def observe(self, images: bool = True) -> dict:
        """{"wrist", "exterior", "qpos", "prompt", "sim"} (module docstring); images=False skips renders."""
        obs = {"qpos": self.qpos(), "prompt": self.trial["prompt"], "sim": self}
        if images and self.renderer is not None:
            mujoco.mj_forward(self.model, self.data)
            obs["wrist"] = self.render(self.T_world_ee() @ self.T_ee_cam, self.K_wrist)
            obs["exterior"] = self.render(self.T_world_ext, self.K_ext)
        return obs

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


__all__ = ["ARM_SPEED", "DT", "FPS", "GRIP_RATE", "GRIP_SWEEP", "MAX_STEPS", "SUBSTEPS", "SimEnv", "build_model", "mount_pose"]
