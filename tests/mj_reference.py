"""MuJoCo's own pose and Jacobians of a site or body frame: the reference kinematics tests use."""

from __future__ import annotations

import mujoco
import numpy as np


def frame_reference(m: mujoco.MjModel, d: mujoco.MjData, kind: str, name: str):
    """(pos [3], R [3, 3], jacp [3, nv], jacr [3, nv]) of frame `name` ("site" or "body") at
    d.qpos, from mj_kinematics + mj_comPos + mj_jacSite / mj_jacBody (updates d)."""
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    if kind == "site":
        i = m.site(name).id
        mujoco.mj_jacSite(m, d, jp, jr, i)
        return d.site_xpos[i].copy(), d.site_xmat[i].reshape(3, 3).copy(), jp, jr
    i = m.body(name).id
    mujoco.mj_jacBody(m, d, jp, jr, i)
    return d.xpos[i].copy(), d.xmat[i].reshape(3, 3).copy(), jp, jr
