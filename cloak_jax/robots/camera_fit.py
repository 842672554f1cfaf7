"""Placing a target embodiment's wrist camera so its tips appear where the source's jaws do.

Cloak's policy sees the target through the same kind of wrist view it was trained on; for a
hand or another arm, the paper mounts the camera with an offset so that the two tips land
roughly where the Robotiq's jaw tips do. `fit_wrist_camera` finds such a pose by least squares
on the tips' pixel positions, regularised towards a starting pose (host side, scipy).
"""

from __future__ import annotations

import mujoco
import numpy as np

from cloak_jax import transforms as tf
from cloak_jax.robots.embodiment import Embodiment


def tip_points_ee(emb: Embodiment, g: float) -> np.ndarray:
    """The two tip sites in the end-effector (flange) frame [2, 3] at gripper g (host FK)."""
    m = emb.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(emb.qpos(emb.arm_home(), g), dtype=np.float64)
    mujoco.mj_kinematics(m, d)
    fl = m.body(emb.ee_body).id
    R, o = d.xmat[fl].reshape(3, 3), d.xpos[fl]
    return np.stack([R.T @ (d.site(s).xpos - o) for s in emb.tip_sites])


def project(K: np.ndarray, T_ee_cam: np.ndarray, P_ee: np.ndarray) -> np.ndarray:
    """Pinhole projection of points in the EE frame [n, 3] -> pixels [n, 2] (u right, v down)."""
    T = np.asarray(T_ee_cam, dtype=np.float64)
    P_cam = (np.asarray(P_ee) - T[:3, 3]) @ T[:3, :3]
    uv = P_cam[:, :2] / P_cam[:, 2:3]
    return uv * np.diag(K)[:2] + K[:2, 2]


def tip_pixels(emb: Embodiment, g: float, T_ee_cam=None, height: int = 180, width: int = 320) -> np.ndarray:
    """Where the two tips appear in the wrist image [2, 2] (pixels, OpenCV convention)."""
    T = emb.wrist_camera.T_ee_cam if T_ee_cam is None else T_ee_cam
    return project(emb.wrist_camera.K(height, width), T, tip_points_ee(emb, g))


def fit_wrist_camera(
    target: Embodiment,
    source: Embodiment,
    g: float = 0.0,
    T_init=None,
    rot_weight: float = 20.0,
    trans_weight: float = 100.0,
    height: int = 180,
    width: int = 320,
) -> tuple[np.ndarray, np.ndarray]:
    """T_ee_cam for `target` whose tips project onto the `source`'s tips (both at gripper g).

    Minimises pixel error (4 residuals) + rot_weight * |rotvec| + trans_weight * |dt| (m) from
    `T_init` (default: the target's current camera). Returns (T_ee_cam [4, 4], pixel residuals
    [2, 2]).
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    K = source.wrist_camera.K(height, width)
    uv_src = tip_pixels(source, g, height=height, width=width)
    P = tip_points_ee(target, g)
    T0 = np.asarray(target.wrist_camera.T_ee_cam if T_init is None else T_init, dtype=np.float64)

    def pose(x):
        return tf.make_T(Rotation.from_rotvec(x[3:]).as_matrix() @ T0[:3, :3], x[:3])

    def residual(x):
        return np.concatenate(
            [(project(K, pose(x), P) - uv_src).ravel(), rot_weight * x[3:], trans_weight * (x[:3] - T0[:3, 3])]
        )

    sol = least_squares(residual, np.concatenate([T0[:3, 3], np.zeros(3)]))
    T = pose(sol.x)
    return T, project(K, T, P) - uv_src
