"""MuJoCo's own renderer for an embodiment's wrist camera (host side, EGL/OSMesa headless).

Used for figures (the quickstart's contact sheet) and as the independent reference that our
JAX rasterizer is checked against. Set ``MUJOCO_GL=egl`` (or ``osmesa``) before importing mujoco
on a machine without a display.
"""

from __future__ import annotations

import copy
import math

import mujoco
import numpy as np

from cloak_jax import transforms as tf
from cloak_jax.robots import WRIST_CAMERA, Embodiment


def wrist_model(emb: Embodiment, T_ee_cam=None, K=None, height: int | None = None) -> mujoco.MjModel:
    """A copy of the embodiment's model whose ``wrist`` camera sits at `T_ee_cam` (OpenCV frame).

    With `K` and `height`, the camera's vertical field of view is set from fy (the principal
    point stays centred: good for figures; the rasterizer's reference render sets it exactly).
    """
    m = copy.deepcopy(emb.mj_model)
    cam = m.camera(WRIST_CAMERA).id
    if T_ee_cam is not None:
        T = np.asarray(T_ee_cam, dtype=np.float64)
        if not tf.is_rigid(T):
            raise ValueError("T_ee_cam must be a 4 x 4 rigid transform")
        m.cam_pos[cam] = T[:3, 3]
        m.cam_quat[cam] = tf.matrix_to_quat_wxyz(T[:3, :3] @ tf.R_CV_MJ)
    if K is not None:
        if height is None:
            raise ValueError("wrist_model: pass height with K")
        m.cam_fovy[cam] = math.degrees(2 * math.atan(height / 2 / float(np.asarray(K)[1, 1])))
    return m


def render_wrist_rgb(
    emb: Embodiment, qpos, height: int = 180, width: int = 320, T_ee_cam=None, renderer=None
) -> np.ndarray:
    """The wrist camera's RGB image [height, width, 3] uint8 at one qpos."""
    m = wrist_model(emb, T_ee_cam, emb.wrist_camera.K(height, width), height)
    d = mujoco.MjData(m)
    d.qpos[:] = emb.check_qpos(np.asarray(qpos, dtype=np.float64).reshape(emb.nq))
    mujoco.mj_forward(m, d)
    own = renderer is None
    r = mujoco.Renderer(m, height, width) if own else renderer
    try:
        r.update_scene(d, camera=WRIST_CAMERA)
        return r.render().copy()
    finally:
        if own:
            r.close()
