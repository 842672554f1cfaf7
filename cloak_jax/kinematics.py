"""Batched forward kinematics in MJX.

Two layers, as everywhere in cloak-jax:
- pure, unbatched kernels that take the `mjx.Model` as an argument (`fk`, `select_sites`,
  ...) for use inside your own jit/vmap;
- host wrappers taking an `Embodiment` and a qpos of any leading batch shape (`forward`,
  `site_poses`, `body_poses`, `geom_poses`, `camera_pose`) that validate concrete input, flatten
  the batch, call one jitted+vmapped kernel and restore the batch shape.

Shapes: ``*b`` any leading batch shape; ``n`` the number of requested frames.
MJX ignores equality constraints: fill coupled finger joints with `Embodiment.qpos`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float
from mujoco import mjx

from cloak_jax.robots import Embodiment


class Poses(NamedTuple):
    """World poses after kinematics: positions [..., k, 3] (m) and rotations [..., k, 3, 3]."""

    xpos: Float[Array, "*b nbody 3"]
    xmat: Float[Array, "*b nbody 3 3"]
    geom_xpos: Float[Array, "*b ngeom 3"]
    geom_xmat: Float[Array, "*b ngeom 3 3"]
    site_xpos: Float[Array, "*b nsite 3"]
    site_xmat: Float[Array, "*b nsite 3 3"]


# ----------------------------------------------------------------------------- pure kernels


def fk(m: mjx.Model, qpos: Float[Array, " nq"]) -> Poses:
    """World poses of every body, geom and site for one qpos (pure; jit/vmap freely)."""
    d = mjx.make_data(m).replace(qpos=qpos)
    d = mjx.kinematics(m, d)
    return Poses(
        xpos=d.xpos,
        xmat=d.xmat.reshape(d.xmat.shape[:-1] + (3, 3)) if d.xmat.shape[-1] == 9 else d.xmat,
        geom_xpos=d.geom_xpos,
        geom_xmat=d.geom_xmat.reshape(d.geom_xmat.shape[:-1] + (3, 3)) if d.geom_xmat.shape[-1] == 9 else d.geom_xmat,
        site_xpos=d.site_xpos,
        site_xmat=d.site_xmat.reshape(d.site_xmat.shape[:-1] + (3, 3)) if d.site_xmat.shape[-1] == 9 else d.site_xmat,
    )


def frame_T(pos: Float[Array, "*b 3"], rot: Float[Array, "*b 3 3"]) -> Float[Array, "*b 4 4"]:
    """Stack a position and rotation into homogeneous transforms."""
    top = jnp.concatenate([rot, pos[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=pos.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


@functools.partial(jax.jit, static_argnames=("kind",))
def _select_batched(m: mjx.Model, qpos: Float[Array, "B nq"], ids, kind: str):
    """One jitted entry for all host wrappers: FK over a flat batch, then gather `ids`."""

    def one(q):
        p = fk(m, q)
        if kind == "site":
            return p.site_xpos[ids], p.site_xmat[ids]
        if kind == "body":
            return p.xpos[ids], p.xmat[ids]
        if kind == "geom":
            return p.geom_xpos[ids], p.geom_xmat[ids]
        raise ValueError(kind)

    return jax.vmap(one)(qpos)


@jax.jit
def _forward_batched(m: mjx.Model, qpos: Float[Array, "B nq"]) -> Poses:
    return jax.vmap(lambda q: fk(m, q))(qpos)


# ----------------------------------------------------------------------------- host wrappers


def _flat_qpos(emb: Embodiment, qpos):
    """Validate (when concrete) and flatten qpos to [B, nq]; returns it and the batch shape."""
    if not isinstance(qpos, jax.core.Tracer):
        qpos = emb.check_qpos(qpos)
    elif qpos.shape[-1:] != (emb.nq,):
        raise ValueError(f"{emb.name}: qpos must end in nq = {emb.nq}, got shape {qpos.shape}")
    batch = tuple(qpos.shape[:-1])
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    return jnp.asarray(qpos, dtype=dtype).reshape((-1, emb.nq)), batch


def _ids(emb: Embodiment, names, obj: mujoco.mjtObj, what: str) -> np.ndarray:
    if isinstance(names, str):
        raise TypeError(f"{what}_names must be a sequence of names, got the string {names!r}; wrap it in a list")
    ids = []
    for n in names:
        if isinstance(n, (int, np.integer)):
            ids.append(int(n))
            continue
        i = mujoco.mj_name2id(emb.mj_model, obj, n)
        if i < 0:
            raise ValueError(f"{emb.name}: no {what} named {n!r}")
        ids.append(i)
    return np.asarray(ids, dtype=np.int32)


def _select(emb: Embodiment, qpos, ids: np.ndarray, kind: str):
    q, batch = _flat_qpos(emb, qpos)
    pos, rot = _select_batched(emb.mjx_model, q, jnp.asarray(ids), kind)
    n = len(ids)
    return pos.reshape(batch + (n, 3)), rot.reshape(batch + (n, 3, 3))


def forward(emb: Embodiment, qpos: Float[Array, "*b nq"]) -> Poses:
    """World poses of every body, geom and site for qpos of any leading batch shape."""
    q, batch = _flat_qpos(emb, qpos)
    poses = _forward_batched(emb.mjx_model, q)
    return Poses(*(x.reshape(batch + x.shape[1:]) for x in poses))


def site_poses(emb: Embodiment, qpos: Float[Array, "*b nq"], site_names) -> tuple[Array, Array]:
    """Sites' world positions [*b, n, 3] (m) and rotations [*b, n, 3, 3]."""
    return _select(emb, qpos, _ids(emb, site_names, mujoco.mjtObj.mjOBJ_SITE, "site"), "site")


def body_poses(emb: Embodiment, qpos: Float[Array, "*b nq"], body_names) -> tuple[Array, Array]:
    """Bodies' world positions [*b, n, 3] and rotations [*b, n, 3, 3]."""
    return _select(emb, qpos, _ids(emb, body_names, mujoco.mjtObj.mjOBJ_BODY, "body"), "body")


def geom_poses(emb: Embodiment, qpos: Float[Array, "*b nq"], geom_ids) -> tuple[Array, Array]:
    """Geoms' world positions [*b, n, 3] and rotations [*b, n, 3, 3] (ids or names)."""
    return _select(emb, qpos, _ids(emb, geom_ids, mujoco.mjtObj.mjOBJ_GEOM, "geom"), "geom")


def ee_pose(emb: Embodiment, qpos: Float[Array, "*b nq"]) -> Float[Array, "*b 4 4"]:
    """T_world_ee: the flange body's world pose [*b, 4, 4]."""
    pos, rot = body_poses(emb, qpos, [emb.ee_body])
    return frame_T(pos[..., 0, :], rot[..., 0, :, :])


def camera_pose(emb: Embodiment, qpos: Float[Array, "*b nq"], T_ee_cam=None) -> Float[Array, "*b 4 4"]:
    """T_world_cam = T_world_ee @ T_ee_cam (OpenCV optical frame), [*b, 4, 4].

    `T_ee_cam` defaults to the nominal `wrist_camera.T_ee_cam`; it may carry its own batch
    shape, broadcast against qpos's.
    """
    T_ee_cam = emb.wrist_camera.T_ee_cam if T_ee_cam is None else T_ee_cam
    T_world_ee = ee_pose(emb, qpos)
    return T_world_ee @ jnp.asarray(T_ee_cam, dtype=T_world_ee.dtype)
