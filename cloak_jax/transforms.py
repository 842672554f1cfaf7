"""Rigid transforms (host side, numpy): the conventions every description file uses.

Conventions, stated once:
- ``T_a_b`` is a 4 x 4 homogeneous matrix mapping points in frame ``b`` to frame ``a``
  (``p_a = T_a_b @ p_b``), so ``T_world_cam = T_world_ee @ T_ee_cam``.
- Euler angles are scipy's lower-case ``"xyz"`` (extrinsic x, then y, then z about the fixed
  axes: ``R = Rz @ Ry @ Rx``), the convention of DROID's 6-vector poses. Angles in radians.
- Quaternions are ``quat_wxyz`` (MuJoCo's order).
- Camera frames are OpenCV's optical frame (x right, y down, z forward) unless a name says
  ``_mj`` (MuJoCo's camera frame: x right, y up, looking along -z).
"""

from __future__ import annotations

import numpy as np

# OpenCV optical frame -> MuJoCo camera frame: flip y and z.
R_CV_MJ = np.diag([1.0, -1.0, -1.0])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def euler_xyz_to_matrix(euler_xyz) -> np.ndarray:
    """Extrinsic xyz Euler angles (rad) -> 3 x 3 rotation, ``R = Rz(c) @ Ry(b) @ Rx(a)``."""
    a, b, c = (float(v) for v in euler_xyz)
    return rot_z(c) @ rot_y(b) @ rot_x(a)


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Inverse of `euler_xyz_to_matrix` (b in [-pi/2, pi/2])."""
    R = np.asarray(R, dtype=np.float64)
    b = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    a = np.arctan2(R[2, 1], R[2, 2])
    c = np.arctan2(R[1, 0], R[0, 0])
    return np.array([a, b, c])


def make_T(R: np.ndarray | None = None, t=None) -> np.ndarray:
    """4 x 4 transform from a rotation (3 x 3) and translation (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def pose6_to_T(pose6) -> np.ndarray:
    """DROID-style [x, y, z, ex, ey, ez] (m, rad, extrinsic xyz) -> 4 x 4."""
    pose6 = np.asarray(pose6, dtype=np.float64)
    return make_T(euler_xyz_to_matrix(pose6[3:]), pose6[:3])


def T_to_pose6(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], matrix_to_euler_xyz(T[:3, :3])])


def invert_T(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def quat_wxyz_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w >= 0), via MuJoCo's own conversion."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).reshape(9))
    return q if q[0] >= 0 else -q


def look_at_cv(eye, target, up_hint) -> np.ndarray:
    """Rotation of an OpenCV camera at ``eye`` looking at ``target``.

    Its z axis points at the target and its image-down axis (y) is as close as possible to
    ``up_hint`` negated... precisely: y = normalize(down - (down . z) z) with ``down = -up_hint``.
    """
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    down = -np.asarray(up_hint, float)
    y = down - np.dot(down, z) * z
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("look_at_cv: up_hint is parallel to the viewing direction; pick another.")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def is_rigid(T, atol: float = 1e-5) -> bool:
    """True if T (4 x 4) is a proper rigid transform (orthonormal R, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )
