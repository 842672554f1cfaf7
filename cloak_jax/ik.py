"""Damped-least-squares (Levenberg-Marquardt) IK in JAX that takes exactly Mink's steps.

One iteration is one `mink.solve_ik` call (mink 1.3.0, read in ``shared/reference/ik_mink.md``):
the QP  min_dq 1/2 dq^T H dq + c^T dq  s.t.  lo <= dq <= hi,  then  q <- q + dq.
Per frame task k with costs w_k (6,), LM damping lm_k, error e_k and Jacobian J_k (gain 1):
    H = sum_k (W_k J_k)^T (W_k J_k) + diag(posture^2 + damping_task^2)
        + (damping + sum_k lm_k ||W_k e_k||^2) I
    c = sum_k (W_k J_k)^T (W_k e_k) + posture^2 * (q - q*)
    lo = gamma (q_min - q),  hi = gamma (q_max - q)        (ConfigurationLimit, gamma = 0.95)
Frame error  e = log(T_frame^-1 T_target)  (SE(3) right-minus, translation first, a body twist)
and  J = -Jl^-1_SE3(e) [R^T jacp; R^T jacr]  (= Mink's  -jlog(T_target^-1 T_frame) J_body).
The box QP is solved exactly by a fixed-count primal-dual active-set loop (`box_qp`), not by
clipping the unconstrained step (which stalls ~1 cm short at limits).

The iteration converges to a (box-constrained) stationary point of the objective
    f(q) = sum_k ||W_k e_k(q)||^2 + ||posture * (q - q*)||^2                   (`objective`);
damping and LM terms shape the path only.

Public API (names stable):
    kn = ik.kin(mj_model, [("site", "tip_left"), ("body", "panda_link8"), ...])   # host, once
    p = ik.params(k, nv, frame_cost, lm_damping, posture_cost, damping_cost, damping, gamma)
    t = ik.Targets(pos [k, 3], rot [k, 3, 3], q_posture [nv])
    q = ik.solve(mjx_model, kn, p, t, q0, n_iters=60)   # jitted; one problem; vmap for batches
    ik.step(...)        one iteration (for your own lax loop)
    ik.objective(...)   f(q) above;  ik.residuals(...) per-frame position (m) / angle (rad) errors
    ik.frames(...)      FK + world Jacobians of the frames;  ik.frame_errors(...) Mink's e and J
    ik.box_qp(H, c, lo, hi)   the exact box-constrained step;  ik.cast(tree, dtype)
For float64 parity with Mink: ``with jax.enable_x64(True):`` and ``ik.cast(x, jnp.float64)`` on
kn, p, t. Warm start: pass the previous solution as q0. `cloak_jax.retarget` builds these for
the paper's two retargeting directions.

Scope: models whose joints are all hinges or slides (nq == nv, so q + dq is MuJoCo's
`mj_integratePos`); every joint limited or not per `jnt_limited`. Frames are bodies or sites.
Shapes: ``k`` frame tasks, ``nv`` DOFs (= nq), ``nb`` bodies, ``ns`` sites.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float, Int
from mujoco import mjx

# ----------------------------------------------------------------------------- host-side setup


class Kin(NamedTuple):
    """Kinematic tables for the frames an IK problem regulates (arrays only; built by `kin`)."""

    frame_row: Int[Array, " k"]  # row of each frame in concat(xpos, site_xpos)
    frame_dofs: Float[Array, "k nv"]  # 1 where DOF j moves frame k (j's body is an ancestor)
    dof_jnt: Int[Array, " nv"]  # joint of each DOF
    dof_hinge: Float[Array, " nv"]  # 1 for hinge, 0 for slide
    q_lo: Float[Array, " nv"]  # joint lower limits (-inf where unlimited)
    q_hi: Float[Array, " nv"]


class Params(NamedTuple):
    """Task weights (Mink's costs, unsquared). All arrays, so new weights never recompile."""

    frame_cost: Float[Array, "k 6"]  # FrameTask costs: 3 position, then 3 orientation
    lm_damping: Float[Array, " k"]  # FrameTask lm_damping
    posture_cost: Float[Array, " nv"]  # PostureTask cost per DOF
    damping_cost: Float[Array, " nv"]  # DampingTask cost per DOF
    damping: Float[Array, ""]  # solve_ik's global `damping` (added to H's diagonal)
    gamma: Float[Array, ""]  # ConfigurationLimit gain


def kin(mj_model: mujoco.MjModel, frames: Sequence[tuple[str, str]]) -> Kin:
    """Resolve frames [("site" | "body", name), ...] and joint tables of `mj_model` (host)."""
    m = mj_model
    bad = [m.joint(j).name for j in range(m.njnt) if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))]
    if bad:
        raise ValueError(f"ik supports hinge and slide joints only; {bad} are not")
    rows, bodies = [], []
    for kind, name in frames:
        if kind not in ("site", "body"):
            raise ValueError(f"frame kind must be 'site' or 'body', got {kind!r} (for {name!r})")
        obj = mujoco.mjtObj.mjOBJ_SITE if kind == "site" else mujoco.mjtObj.mjOBJ_BODY
        i = mujoco.mj_name2id(m, obj, name)
        if i < 0:
            raise ValueError(f"no {kind} named {name!r} in the model")
        rows.append(m.nbody + i if kind == "site" else i)  # row in concat(xpos, site_xpos)
        bodies.append(int(m.site_bodyid[i]) if kind == "site" else i)
    dof_jnt = np.asarray(m.dof_jntid, dtype=np.int32)
    mask = np.zeros((len(frames), m.nv))
    for k, b in enumerate(bodies):
        while b > 0:  # walk to the world body; every DOF of an ancestor moves the frame
            mask[k, m.dof_bodyid == b] = 1.0
            b = int(m.body_parentid[b])
    lim = m.jnt_limited[dof_jnt].astype(bool)
    q_lo = np.where(lim, m.jnt_range[dof_jnt, 0], -np.inf)
    q_hi = np.where(lim, m.jnt_range[dof_jnt, 1], np.inf)
    hinge = (m.jnt_type[dof_jnt] == int(mujoco.mjtJoint.mjJNT_HINGE)).astype(np.float64)
    return Kin(np.asarray(rows, np.int32), mask, dof_jnt, hinge, q_lo, q_hi)


def params(k: int, nv: int, frame_cost, lm_damping, posture_cost, damping_cost, damping=1e-12, gamma=0.95) -> Params:
    """Broadcast weights to their shapes (host; scalars or per-task / per-DOF arrays)."""
    return Params(
        frame_cost=np.broadcast_to(np.asarray(frame_cost, np.float64), (k, 6)).copy(),
        lm_damping=np.broadcast_to(np.asarray(lm_damping, np.float64), (k,)).copy(),
        posture_cost=np.broadcast_to(np.asarray(posture_cost, np.float64), (nv,)).copy(),
        damping_cost=np.broadcast_to(np.asarray(damping_cost, np.float64), (nv,)).copy(),
        damping=np.float64(damping),
        gamma=np.float64(gamma),
    )


def cast(tree, dtype):
    """Float leaves of a Kin/Params pytree to `dtype` (float64 under jax_enable_x64 for parity)."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype) if np.issubdtype(np.asarray(x).dtype, np.floating) else jnp.asarray(x), tree)


# ----------------------------------------------------------------------------- SO(3) / SE(3)
# Tangents are [v, w] (translation first, Mink's order). Small-angle branches use Taylor series
# so values stay finite; jnp.where evaluates both branches, hence the "safe" denominators.


def skew(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    z = jnp.zeros_like(w[0])
    return jnp.array([[z, -w[2], w[1]], [w[2], z, -w[0]], [-w[1], w[0], z]])


def mat_to_quat(R: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Rotation matrix -> unit quaternion wxyz (Shepperd, the branch MuJoCo and Mink take)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    eps = jnp.finfo(R.dtype).tiny
    s0 = 2.0 * jnp.sqrt(jnp.maximum(tr + 1.0, eps))
    s1 = 2.0 * jnp.sqrt(jnp.maximum(1.0 + R[0, 0] - R[1, 1] - R[2, 2], eps))
    s2 = 2.0 * jnp.sqrt(jnp.maximum(1.0 + R[1, 1] - R[0, 0] - R[2, 2], eps))
    s3 = 2.0 * jnp.sqrt(jnp.maximum(1.0 + R[2, 2] - R[0, 0] - R[1, 1], eps))
    q0 = jnp.array([0.25 * s0, (R[2, 1] - R[1, 2]) / s0, (R[0, 2] - R[2, 0]) / s0, (R[1, 0] - R[0, 1]) / s0])
    q1 = jnp.array([(R[2, 1] - R[1, 2]) / s1, 0.25 * s1, (R[0, 1] + R[1, 0]) / s1, (R[0, 2] + R[2, 0]) / s1])
    q2 = jnp.array([(R[0, 2] - R[2, 0]) / s2, (R[0, 1] + R[1, 0]) / s2, 0.25 * s2, (R[1, 2] + R[2, 1]) / s2])
    q3 = jnp.array([(R[1, 0] - R[0, 1]) / s3, (R[0, 2] + R[2, 0]) / s3, (R[1, 2] + R[2, 1]) / s3, 0.25 * s3])
    q = jnp.where(
        tr > 0.0, q0, jnp.where((R[0, 0] > R[1, 1]) & (R[0, 0] > R[2, 2]), q1, jnp.where(R[1, 1] > R[2, 2], q2, q3))
    )
    return q / jnp.linalg.norm(q)


def so3_log(R: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """Rotation vector of R, angle in [0, pi] (the shortest rotation, as Mink's so3_log)."""
    q = mat_to_quat(R)
    q = jnp.where(q[0] < 0.0, -q, q)
    n = jnp.linalg.norm(q[1:])
    small = n < 1e-7
    # angle / n = 2 atan2(n, w) / n -> 2 / w as n -> 0 (w -> 1)
    scale = jnp.where(small, 2.0 / q[0], 2.0 * jnp.arctan2(n, q[0]) / jnp.where(small, 1.0, n))
    return scale * q[1:]


def _jl_inv_beta(t2):
    """beta(theta) in Jl^-1 = I - W/2 + beta W^2 (also V^-1 of the SE(3) log); t2 = theta^2."""
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    th = jnp.sqrt(t2s)
    exact = (1.0 - th * jnp.sin(th) / (2.0 * (1.0 - jnp.cos(th)))) / t2s
    series = (1.0 / 12.0) * (1.0 + t2 / 60.0 * (1.0 + t2 / 42.0 * (1.0 + t2 / 40.0)))
    return jnp.where(small, series, exact)


def so3_jl_inv(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    W = skew(w)
    return jnp.eye(3, dtype=w.dtype) - 0.5 * W + _jl_inv_beta(w @ w) * (W @ W)


def se3_log(p: Float[Array, "3"], R: Float[Array, "3 3"]) -> Float[Array, "6"]:
    """log of the transform (R, p): [V^-1(w) p, w]."""
    w = so3_log(R)
    return jnp.concatenate([so3_jl_inv(w) @ p, w])  # V^-1 = Jl^-1 of SO(3)


def _se3_Q(c: Float[Array, "6"]) -> Float[Array, "3 3"]:
    """Q(v, w) of SE(3)'s left Jacobian (Sola et al. eq. 180; Mink's _getQ)."""
    v, w = c[:3], c[3:]
    t2 = w @ w
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    th = jnp.sqrt(t2s)
    t4 = t2s * t2s
    st, ct = jnp.sin(th), jnp.cos(th)
    B = jnp.where(small, 1.0 / 6.0 - t2 / 120.0, (th - st) / (t2s * th))
    C = jnp.where(small, -1.0 / 24.0 + t2 / 720.0, (1.0 - 0.5 * t2s - ct) / t4)
    D = jnp.where(small, -1.0 / 60.0, (2.0 * th - 3.0 * st + th * ct) / (2.0 * t4 * th))
    V, W = skew(v), skew(w)
    VW, WV = V @ W, W @ V
    WVW = WV @ W
    VWW = VW @ W
    return 0.5 * V + B * (WV + VW + WVW) - C * (VWW - VWW.T - 3.0 * WVW) + D * (WVW @ W + W @ WVW)


_MINK_JLOG_EPS = 1e-10  # mink.lie.utils.get_epsilon(float64), on theta^2


def se3_jl_inv(c: Float[Array, "6"]) -> Float[Array, "6 6"]:
    """Inverse left Jacobian of SE(3) at tangent c = [v, w].

    Mink's convention, kept for parity: below theta^2 = 1e-10 it returns the identity (dropping
    the exact -Q(v, 0) = -skew(v)/2 block); this changes the path only where the rotation error
    is under 1e-5 rad, never the error itself.
    """
    J = so3_jl_inv(c[3:])
    top = jnp.concatenate([J, -J @ _se3_Q(c) @ J], axis=1)
    bottom = jnp.concatenate([jnp.zeros_like(J), J], axis=1)
    full = jnp.concatenate([top, bottom], axis=0)
    return jnp.where(c[3:] @ c[3:] < _MINK_JLOG_EPS, jnp.eye(6, dtype=c.dtype), full)


# ----------------------------------------------------------------------------- kinematics


class Frames(NamedTuple):
    """World poses and world-aligned Jacobians of the k regulated frames (as mj_jac returns)."""

    pos: Float[Array, "k 3"]
    rot: Float[Array, "k 3 3"]
    jacp: Float[Array, "k 3 nv"]
    jacr: Float[Array, "k 3 nv"]


def frames(m: mjx.Model, kn: Kin, q: Float[Array, " nv"]) -> Frames:
    """FK (`mjx.kinematics`) and analytic Jacobians of the frames in `kn` at q (pure).

    Column j of a frame's Jacobian: hinge  jacp = a_j x (p - anchor_j), jacr = a_j;
    slide  jacp = a_j, jacr = 0; zero unless DOF j is upstream of the frame. This is what
    MuJoCo's mj_jac computes for hinge/slide trees, from one FK pass (no com_pos needed).
    """
    d = mjx.kinematics(m, mjx.make_data(m).replace(qpos=q))
    pos_all = jnp.concatenate([d.xpos, d.site_xpos], axis=0)
    rot_all = jnp.concatenate([d.xmat.reshape(-1, 3, 3), d.site_xmat.reshape(-1, 3, 3)], axis=0)
    pos, rot = pos_all[kn.frame_row], rot_all[kn.frame_row]
    axis = d.xaxis[kn.dof_jnt]  # (nv, 3)
    anchor = d.xanchor[kn.dof_jnt]
    lever = pos[:, None, :] - anchor[None, :, :]  # (k, nv, 3)
    hinge = kn.dof_hinge[None, :, None]
    jp = hinge * jnp.cross(axis[None], lever) + (1.0 - hinge) * axis[None]
    jr = hinge * jnp.broadcast_to(axis[None], jp.shape)
    mask = kn.frame_dofs[:, :, None]
    return Frames(pos, rot, jnp.swapaxes(jp * mask, 1, 2), jnp.swapaxes(jr * mask, 1, 2))


def frame_errors(f: Frames, tgt_pos: Float[Array, "k 3"], tgt_rot: Float[Array, "k 3 3"]):
    """Mink's FrameTask errors e_k = log(T_frame^-1 T_target) [k, 6] and Jacobians [k, 6, nv]."""

    def one(p, R, jp, jr, pt, Rt):
        e = se3_log(R.T @ (pt - p), R.T @ Rt)
        J_body = jnp.concatenate([R.T @ jp, R.T @ jr], axis=0)
        return e, -se3_jl_inv(e) @ J_body

    return jax.vmap(one)(f.pos, f.rot, f.jacp, f.jacr, tgt_pos, tgt_rot)


class Targets(NamedTuple):
    """What one solve aims at: frame poses and the posture target."""

    pos: Float[Array, "k 3"]  # world positions (m)
    rot: Float[Array, "k 3 3"]  # world rotations
    q_posture: Float[Array, " nv"]  # PostureTask target q*


class Residuals(NamedTuple):
    """How far each frame is from its target after a solve."""

    pos: Float[Array, " k"]  # Euclidean position error (m)
    rot: Float[Array, " k"]  # geodesic rotation error (rad), in [0, pi]


def residuals(m: mjx.Model, kn: Kin, t: Targets, q: Float[Array, " nv"]) -> Residuals:
    """Per-frame position (m) and rotation (rad) errors at q, from FK (pure)."""
    f = frames(m, kn, q)
    pos = jnp.linalg.norm(t.pos - f.pos, axis=-1)
    rot = jnp.linalg.norm(jax.vmap(lambda R, Rt: so3_log(R.T @ Rt))(f.rot, t.rot), axis=-1)
    return Residuals(pos, rot)


def objective(m: mjx.Model, kn: Kin, p: Params, t: Targets, q: Float[Array, " nv"]) -> Float[Array, ""]:
    """f(q) = sum_k ||W_k e_k||^2 + ||posture (q - q*)||^2: what the iteration minimizes."""
    e, _ = frame_errors(frames(m, kn, q), t.pos, t.rot)
    return jnp.sum((p.frame_cost * e) ** 2) + jnp.sum((p.posture_cost * (q - t.q_posture)) ** 2)


# ----------------------------------------------------------------------------- the step


def box_qp(
    H: Float[Array, "n n"], c: Float[Array, " n"], lo: Float[Array, " n"], hi: Float[Array, " n"], n_pass: int = 8
) -> Float[Array, " n"]:
    """argmin 1/2 x^T H x + c^T x  s.t. lo <= x <= hi, for SPD H and lo <= 0 <= hi (pure).

    Primal-dual active set (Hintermueller, Ito & Kunisch 2002), at most `n_pass` passes: solve
    the free DOFs with the others held at their bounds (one Cholesky), then fix a free DOF that
    left the box and release a fixed one whose multiplier has the wrong sign; stop when the
    active set repeats (then x is the exact KKT point). Most IK steps touch no limit and stop
    after the first solve; under vmap the loop runs until every problem of the batch is done.
    A final clip keeps x in the box even if the budget ran out, so limits hold regardless.
    """
    n = H.shape[0]
    eye = jnp.eye(n, dtype=H.dtype)

    def solve_with(at_lo, at_hi):
        fixed = at_lo | at_hi
        x_fix = jnp.where(at_lo, lo, jnp.where(at_hi, hi, 0.0))
        Hm = jnp.where(fixed[:, None] | fixed[None, :], eye, H)
        rhs = jnp.where(fixed, x_fix, -(c + H @ x_fix))
        x = jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(Hm), True), rhs)
        return jnp.where(fixed, x_fix, x)

    def update(at_lo, at_hi, x):
        g = H @ x + c  # at a lower bound the multiplier is g >= 0, at an upper one -g >= 0
        free = ~(at_lo | at_hi)
        new_lo = (free & (x < lo)) | (at_lo & (g > 0.0))
        new_hi = (free & (x > hi)) | (at_hi & (g < 0.0))
        changed = jnp.any(new_lo != at_lo) | jnp.any(new_hi != at_hi)
        return new_lo, new_hi, changed

    def body(state):
        at_lo, at_hi, _, _, i = state
        x = solve_with(at_lo, at_hi)
        at_lo, at_hi, changed = update(at_lo, at_hi, x)
        return at_lo, at_hi, x, changed, i + 1

    none = jnp.zeros(n, dtype=bool)
    state = (none, none, jnp.zeros_like(c), jnp.array(True), jnp.array(0))
    _, _, x, _, _ = jax.lax.while_loop(lambda s: s[3] & (s[4] < n_pass), body, state)
    return jnp.clip(x, lo, hi)


def step(m: mjx.Model, kn: Kin, p: Params, t: Targets, q: Float[Array, " nv"], n_pass: int = 8) -> Float[Array, " nv"]:
    """One Mink iteration (solve_ik + integrate) from q; returns the new q (pure)."""
    e, J = frame_errors(frames(m, kn, q), t.pos, t.rot)
    We = p.frame_cost * e  # (k, 6); Mink's weighted error is W(-e), its c = -(W(-e))^T WJ
    WJ = p.frame_cost[:, :, None] * J  # (k, 6, nv)
    mu = jnp.sum(p.lm_damping * jnp.sum(We**2, axis=1))
    WJ = WJ.reshape(-1, WJ.shape[-1])
    diag = p.posture_cost**2 + p.damping_cost**2 + p.damping + mu
    H = WJ.T @ WJ + jnp.diag(diag)
    c = WJ.T @ We.reshape(-1) + p.posture_cost**2 * (q - t.q_posture)
    big = jnp.asarray(1e30, q.dtype)  # unlimited DOFs: an inactive bound
    lo = jnp.where(jnp.isfinite(kn.q_lo), p.gamma * (kn.q_lo - q), -big)
    hi = jnp.where(jnp.isfinite(kn.q_hi), p.gamma * (kn.q_hi - q), big)
    # In exact arithmetic q + dq stays inside the limits; the clip only removes rounding (1 ulp).
    return jnp.clip(q + box_qp(H, c, lo, hi, n_pass), kn.q_lo, kn.q_hi)


@functools.partial(jax.jit, static_argnames=("n_iters", "n_pass"))
def solve(m: mjx.Model, kn: Kin, p: Params, t: Targets, q0: Float[Array, " nv"], n_iters: int, n_pass: int = 8):
    """`n_iters` Mink iterations from q0 (one problem; vmap it for batches). Returns q [nv].

    q0 is first projected into the joint limits (Mink would instead pull it back 95 % per
    iteration); from there every iterate stays inside.
    """
    q0 = jnp.clip(q0, kn.q_lo, kn.q_hi)
    return jax.lax.fori_loop(0, n_iters, lambda _, q: step(m, kn, p, t, q, n_pass), q0)

