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

Speed (XLA:CPU pays per kernel launched in a while-loop body, so the loop is written for few
fused kernels): the solver's FK and Jacobians come from `kn.chain` (`kinematics.chain_poses`:
only the joints upstream of the frames, pointer-jumping composition; equal to MJX's FK and
MuJoCo's mj_jac to rounding), Mink's SE(3) log / jlog as elementwise closed forms, H and c from
one matmul, DOFs that move no frame in closed form, and linear solves by divide-free Gauss-Jordan
(`_gj_solve`) instead of LAPACK. `frames`, `residuals` and `objective` still use MJX.

The iteration converges to a (box-constrained) stationary point of the objective
    f(q) = sum_k ||W_k e_k(q)||^2 + ||posture * (q - q*)||^2                   (`objective`);
damping and LM terms shape the path only.

Public API (names stable):
    kn = ik.kin(mj_model, [("site", "tip_left"), ("body", "panda_link8"), ...])   # host, once
    p = ik.params(k, nv, frame_cost, lm_damping, posture_cost, damping_cost, damping, gamma)
    t = ik.Targets(pos [k, 3], rot [k, 3, 3], q_posture [nv])
    q = ik.solve(mjx_model, kn, p, t, q0, n_iters=60)   # jitted; one problem; vmap for batches
    ik.step(...)        one iteration (for your own lax loop; kinematics from kn.chain, m unused)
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

from cloak_jax import kinematics

# ----------------------------------------------------------------------------- host-side setup


class Kin(NamedTuple):
    """Kinematic tables for the frames an IK problem regulates (arrays only; built by `kin`)."""

    frame_row: Int[Array, " k"]  # row of each frame in concat(xpos, site_xpos)
    frame_dofs: Float[Array, "k nv"]  # 1 where DOF j moves frame k (j's body is an ancestor)
    dof_jnt: Int[Array, " nv"]  # joint of each DOF
    dof_hinge: Float[Array, " nv"]  # 1 for hinge, 0 for slide
    q_lo: Float[Array, " nv"]  # joint lower limits (-inf where unlimited)
    q_hi: Float[Array, " nv"]
    chain: kinematics.Chain  # the frames' kinematic tree, for the solver's own FK + Jacobian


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
    kinematics.check_hinge_slide(m, "ik")
    rows, bodies = [], []
    for kind, i, body in kinematics.resolve_frames(m, frames):
        rows.append(m.nbody + i if kind == "site" else i)  # row in concat(xpos, site_xpos)
        bodies.append(body)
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
    return Kin(np.asarray(rows, np.int32), mask, dof_jnt, hinge, q_lo, q_hi, kinematics.chain(m, frames))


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
# The solver's inner loop, written for XLA:CPU, where a while-loop body pays per kernel launched:
# the chain's own FK (`kinematics.chain_poses`, a few fused kernels), body-frame Jacobians and
# Mink's error terms as elementwise formulas on stacks of 3x3s (no tiny matmuls, no gathers),
# one matmul for H and c together, DOFs that move no frame solved in closed form, and the box QP
# by Gauss-Jordan elimination (multiplies and adds only: ~n/2 fused kernels; no LAPACK calls).


def _mm(A, B):
    """A @ B for stacks [..., m, 3] @ [..., 3, n], as three broadcast products (one fusion)."""
    return A[..., :, 0:1] * B[..., 0:1, :] + A[..., :, 1:2] * B[..., 1:2, :] + A[..., :, 2:3] * B[..., 2:3, :]


def _skew_b(w):
    """skew(w) for stacks [..., 3] -> [..., 3, 3]."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def _so3_log_b(R):
    """so3_log for stacks [..., 3, 3] -> [..., 3] (the same Shepperd branches, elementwise)."""
    r = lambda i, j: R[..., i, j]
    tr = r(0, 0) + r(1, 1) + r(2, 2)
    eps = jnp.finfo(R.dtype).tiny
    s0 = 2.0 * jnp.sqrt(jnp.maximum(tr + 1.0, eps))
    s1 = 2.0 * jnp.sqrt(jnp.maximum(1.0 + r(0, 0) - r(1, 1) - r(2, 2), eps))
    s2 = 2.0 * jnp.sqrt(jnp.maximum(1.0 + r(1, 1) - r(0, 0) - r(2, 2), eps))
    s3 = 2.0 * jnp.sqrt(jnp.maximum(1.0 + r(2, 2) - r(0, 0) - r(1, 1), eps))
    b0 = tr > 0.0
    b1 = (r(0, 0) > r(1, 1)) & (r(0, 0) > r(2, 2))
    b2 = r(1, 1) > r(2, 2)
    sel = lambda a0, a1, a2, a3: jnp.where(b0, a0, jnp.where(b1, a1, jnp.where(b2, a2, a3)))
    qw = sel(0.25 * s0, (r(2, 1) - r(1, 2)) / s1, (r(0, 2) - r(2, 0)) / s2, (r(1, 0) - r(0, 1)) / s3)
    qx = sel((r(2, 1) - r(1, 2)) / s0, 0.25 * s1, (r(0, 1) + r(1, 0)) / s2, (r(0, 2) + r(2, 0)) / s3)
    qy = sel((r(0, 2) - r(2, 0)) / s0, (r(0, 1) + r(1, 0)) / s1, 0.25 * s2, (r(1, 2) + r(2, 1)) / s3)
    qz = sel((r(1, 0) - r(0, 1)) / s0, (r(0, 2) + r(2, 0)) / s1, (r(1, 2) + r(2, 1)) / s2, 0.25 * s3)
    inv = 1.0 / jnp.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    sgn = jnp.where(qw < 0.0, -inv, inv)  # normalize, and take the w >= 0 hemisphere
    qw, qx, qy, qz = qw * sgn, qx * sgn, qy * sgn, qz * sgn
    n = jnp.sqrt(qx * qx + qy * qy + qz * qz)
    small = n < 1e-7
    scale = jnp.where(small, 2.0 / qw, 2.0 * jnp.arctan2(n, qw) / jnp.where(small, 1.0, n))
    return jnp.stack([scale * qx, scale * qy, scale * qz], -1)


def _cross_b(a, b, axis=-1):
    """a x b for stacks with the 3-vector on `axis` (elementwise)."""
    c = lambda x, i: jax.lax.index_in_dim(x, i, axis, keepdims=False)
    return jnp.stack([c(a, 1) * c(b, 2) - c(a, 2) * c(b, 1), c(a, 2) * c(b, 0) - c(a, 0) * c(b, 2), c(a, 0) * c(b, 1) - c(a, 1) * c(b, 0)], axis)


def _frame_scalars(R, P, t_rot, t_pos):
    """Per frame: w, v (Mink's error e = [v, w]) and the scalar coefficients of Jl^-1 and Q.

    Returns [k, 10] = [w, v, beta, B, C, D], the same values as `se3_log`, `_jl_inv_beta` and
    `_se3_Q` (identical branches and thresholds), with fewer transcendental ops: Shepperd's
    quaternion is used unnormalized and scaled by its s (no sqrt, no divide: the log is
    scale-invariant), and sin/cos of the angle come from the quaternion's double angle.
    """
    # optimization_barrier marks where a value is materialized once (one kernel per stage);
    # without them XLA:CPU splits this deep, heavily shared DAG into ~20 tiny kernels.
    RT = jnp.swapaxes(R, -1, -2)
    Re = _mm(RT, t_rot)
    pe = _mm(RT, (t_pos - P)[..., :, None])
    x = jax.lax.optimization_barrier(jnp.concatenate([Re, pe], -1))  # [k, 3, 4]
    Re, pe = x[..., :3], x[..., 3]
    r = lambda i, j: Re[..., i, j]
    tr = r(0, 0) + r(1, 1) + r(2, 2)
    b0 = tr > 0.0
    b1 = (r(0, 0) > r(1, 1)) & (r(0, 0) > r(2, 2))
    b2 = r(1, 1) > r(2, 2)
    sel = lambda a0, a1, a2, a3: jnp.where(b0, a0, jnp.where(b1, a1, jnp.where(b2, a2, a3)))
    arg = jnp.maximum(
        sel(tr + 1.0, 1.0 + r(0, 0) - r(1, 1) - r(2, 2), 1.0 + r(1, 1) - r(0, 0) - r(2, 2), 1.0 + r(2, 2) - r(0, 0) - r(1, 1)),
        jnp.finfo(R.dtype).tiny,
    )  # = s^2 / 4 of the chosen branch
    d21, d02, d10 = r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)
    s01, s02, s12 = r(0, 1) + r(1, 0), r(0, 2) + r(2, 0), r(1, 2) + r(2, 1)
    qw = sel(arg, d21, d02, d10)  # s * (Shepperd's quaternion)
    qv = jnp.stack([sel(d21, arg, s01, s02), sel(d02, s01, arg, s12), sel(d10, s02, s12, arg)], -1)
    qv = jnp.where(qw[..., None] < 0.0, -qv, qv)  # the w >= 0 hemisphere (shortest rotation)
    qw = jnp.abs(qw)
    x = jax.lax.optimization_barrier(jnp.concatenate([qw[..., None], qv, pe], -1))  # [k, 7]
    qw, qv, pe = x[..., 0], x[..., 1:4], x[..., 4:7]
    nn = jnp.sum(qv * qv, -1)
    qq = qw * qw + nn
    n = jnp.sqrt(nn)
    small_log = nn < 1e-14 * qq  # |q_vec| < 1e-7 for the unit quaternion
    th = 2.0 * jnp.arctan2(n, qw)  # rotation angle in [0, pi]
    # Below, every divide has one user (distinct expressions, so CSE keeps them apart) and XLA
    # fuses them all into one kernel; only n and th are shared.
    n_s = jnp.where(small_log, 1.0, n)
    w = jnp.where(small_log[..., None], 2.0 * qv * _recip(qw)[..., None], th[..., None] * qv * _recip(n_s)[..., None])
    t2 = th * th
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    ths = jnp.where(small, 1.0, th)
    # with sin th = 2 qw n / qq, cos th = (qw^2 - nn) / qq (double angle of the unit quaternion):
    series = (1.0 / 12.0) * (1.0 + t2 / 60.0 * (1.0 + t2 / 42.0 * (1.0 + t2 / 40.0)))
    beta = jnp.where(small, series, (n_s - 0.5 * qw * ths) * _recip(n_s * t2s))  # (1 - th sin / (2 (1 - cos))) / th^2
    wxp = _cross_b(w, pe)
    v = pe - 0.5 * wxp + beta[..., None] * _cross_b(w, wxp)  # V^-1(w) pe = Jl^-1(w) pe
    B = jnp.where(small, 1.0 / 6.0 - t2 / 120.0, (ths * qq - 2.0 * qw * n) * _recip(qq * t2s * ths))
    C = jnp.where(small, -1.0 / 24.0 + t2 / 720.0, ((1.0 - 0.5 * t2s) * qq - (qw * qw - nn)) * _recip(qq * t2s * t2s))
    D = jnp.where(small, -1.0 / 60.0, (2.0 * ths * qq - 6.0 * qw * n + ths * (qw * qw - nn)) * _recip(2.0 * qq * t2s * t2s * ths))
    return jnp.concatenate([w, v, jnp.stack([beta, B, C, D, t2], -1)], -1)


def _se3_Q_b(v, w, B, C, D):
    """_se3_Q for stacks v, w [..., 3] and its coefficients [..., 1, 1] -> [..., 3, 3]."""
    V, W = _skew_b(v), _skew_b(w)
    VW, WV = _mm(V, W), _mm(W, V)
    WVW = _mm(WV, W)
    VWW = _mm(VW, W)
    return 0.5 * V + B * (WV + VW + WVW) - C * (VWW - jnp.swapaxes(VWW, -1, -2) - 3.0 * WVW) + D * (_mm(WVW, W) + _mm(W, WVW))


def _jlog_blocks(sc):
    """Blocks of Mink's SE(3) jlog^-1 = [[Jc, -G], [0, Jc]] per frame from `_frame_scalars`.

    Jc = Jl^-1(w) = (1 - beta t2) I - W/2 + beta w w^T,  G = Jc Q Jc with Q in closed form
    (s = v.w, u = v x w; from W V = v w^T - s I and friends):
        Q = V/2 - (B + C) s W + B (v w^T + w v^T) - C (w u^T - u w^T) - 2 D s w w^T
            + 2 s (D t2 - B) I.
    Below Mink's cut-off (t2 < 1e-10) Jc = I and G = 0;     returns [k, 18] = [Jc | G] (3 x 6, row-major).
    """
    w, v = sc[..., 0:3], sc[..., 3:6]
    beta, B, C, D, t2 = (sc[..., i, None, None] for i in range(6, 11))
    s = jnp.sum(v * w, -1)[..., None, None]
    u = _cross_b(v, w)
    col = lambda x: x[..., :, None]
    row = lambda x: x[..., None, :]
    eye = jnp.eye(3, dtype=sc.dtype)
    Wm, Vm = _skew_b(w), _skew_b(v)
    wwT = col(w) * row(w)
    Ji = (1.0 - beta * t2) * eye - 0.5 * Wm + beta * wwT
    Q = (0.5 * Vm - (B + C) * s * Wm + B * (col(v) * row(w) + col(w) * row(v)) - C * (col(w) * row(u) - col(u) * row(w))
         - 2.0 * D * s * wwT + 2.0 * s * (D * t2 - B) * eye)
    x = jax.lax.optimization_barrier(jnp.concatenate([Ji, Q], -1))
    Ji, Q = x[..., :3], x[..., 3:]
    G = _mm(_mm(Ji, Q), Ji)
    cut = t2 < _MINK_JLOG_EPS  # Mink's identity cut-off of the SE(3) jlog
    out = jnp.concatenate([jnp.where(cut, eye, Ji), jnp.where(cut, 0.0, G)], -1)  # [k, 3, 6]
    return out.reshape(out.shape[:-2] + (18,))


def _errors_and_jacobians(ch: kinematics.Chain, t: Targets, q):
    """Mink's frame errors e [k, 6] and Jacobians J [k, 6, nc] over the chain's nc DOFs."""
    T = kinematics.chain_poses(ch, q)
    nc = len(ch.dofs)
    Tf = kinematics._take(T, ch.frame_nodes, -3)
    R, P = Tf[..., :3], Tf[..., 3]  # [k, 3, 3], [k, 3]
    dt = T.dtype
    sc = jax.lax.optimization_barrier(_frame_scalars(R, P, jnp.asarray(t.rot, dt), jnp.asarray(t.pos, dt)))
    M = jax.lax.optimization_barrier(_jlog_blocks(sc))  # [k, 18]: Jc (3x3), G (3x3), row-major
    M = M.reshape(M.shape[:-1] + (3, 6))
    Jc, G = M[..., :3], M[..., 3:]
    w, v = sc[..., 0:3], sc[..., 3:6]
    RT = jnp.swapaxes(R, -1, -2)
    a = jnp.swapaxes(T[..., :nc, :, 2], -1, -2)[..., None, :, :]  # world axes [1, 3, nc]
    o = jnp.swapaxes(T[..., :nc, :, 3], -1, -2)[..., None, :, :]  # anchors [1, 3, nc]
    ra = _mm(RT, a)  # R^T a  [k, 3, nc]
    rl = _mm(RT, P[..., :, None] - o)  # R^T (p - anchor)
    hinge = jnp.asarray(np.asarray(ch.kinds[:nc]) == 0, dt)
    up = jnp.asarray(ch.upstream, dt)[..., :, None, :]  # [k, 1, nc]
    jp = up * (hinge * _cross_b(ra, rl, -2) + (1.0 - hinge) * ra)  # R^T jacp
    jr = up * hinge * ra  # R^T jacr
    J = -jnp.concatenate([_mm(Jc, jp) - _mm(G, jr), _mm(Jc, jr)], axis=-2)  # [k, 6, nc]
    return jnp.concatenate([v, w], -1), J


def _recip(x):
    """1 / x without a divide instruction: a bit-pattern first guess and Newton steps (pure).

    y <- y (2 - x y) from the classic magic-constant guess (relative error <= 5.1 %) reaches the
    correctly rounded reciprocal within 1 ulp after 4 steps in float32 and 5 in float64 (checked
    over 2e6 magnitudes in 1e-26..1e26). Only multiplies and adds, so XLA:CPU fuses it into each
    consumer; a shared divide (or the reciprocal XLA rewrites `A / s` into) is an expensive op
    with several users and so becomes a kernel of its own, several per elimination step.
    The sign is carried separately; |x| is clamped to [tiny, 1 / tiny] of the dtype first (the
    guess needs a normal number below ~2^126 / 2^1022), so 0 and subnormals give 1 / tiny (huge,
    finite) and inf gives tiny, where a divide gives inf and 0.
    """
    f64 = x.dtype == jnp.float64
    it = jnp.int64 if f64 else jnp.int32
    fi = jnp.finfo(x.dtype)
    a = jnp.clip(jnp.abs(x), fi.tiny, 1.0 / fi.tiny)
    magic = jnp.asarray(0x7FDE623822835EEA if f64 else 0x7EF311C7, it)
    y = jax.lax.bitcast_convert_type(magic - jax.lax.bitcast_convert_type(a, it), x.dtype)
    for _ in range(5 if f64 else 4):
        y = y * (2.0 - a * y)
    return jnp.where(x < 0.0, -y, y)


def _gj_solve(M, r):
    """x = M^-1 r for SPD M [..., n, n] by Gauss-Jordan elimination without pivoting (pure).

    SPD: every leading block is SPD, so no pivoting. Step p divides pivot row p by its pivot
    (`_recip`, no divide instruction) and subtracts multiples of it from every other row:
        A_p <- A_p / a_pp,   A_i <- A_i - a_ip A_p  (i != p)   on the augmented [M | r].
    Written so (multiplies and adds only), XLA:CPU fuses two consecutive steps into one kernel:
    ~n/2 kernels per solve in a while-loop body (the 3x3-block adjugate form this replaces
    split into ~35 tiny kernels for n = 9). No LAPACK calls: those would also keep XLA from
    compiling a small loop into one kernel.
    """
    n = M.shape[-1]
    A = jnp.concatenate([M, r[..., None]], axis=-1)
    rows = np.arange(n)[:, None]
    for p in range(n):
        row = A[..., p : p + 1, :] * _recip(A[..., p : p + 1, p : p + 1])
        A = jnp.where(rows == p, row, A - A[..., :, p : p + 1] * row)
    return A[..., :, n]


def box_qp(
    H: Float[Array, "n n"], c: Float[Array, " n"], lo: Float[Array, " n"], hi: Float[Array, " n"], n_pass: int = 8
) -> Float[Array, " n"]:
    """argmin 1/2 x^T H x + c^T x  s.t. lo <= x <= hi, for SPD H and lo <= 0 <= hi (pure).

    Primal-dual active set (Hintermueller, Ito & Kunisch 2002), at most `n_pass` passes: solve
    the free DOFs with the others held at their bounds, then fix a free DOF that left the box and
    release a fixed one whose multiplier has the wrong sign; stop when the active set repeats
    (then x is the exact KKT point). DOFs with lo = hi are held there throughout (releasing one
    on a multiplier sign flip only spends passes). The first pass (nothing else fixed) runs outside the loop: most
    IK steps touch no limit and stop there; under vmap the loop runs until every problem of the
    batch is done. A final clip keeps x in the box even if the budget ran out.
    """
    n = H.shape[-1]
    eye = jnp.eye(n, dtype=H.dtype)

    def solve_with(at_lo, at_hi):
        fixed = at_lo | at_hi
        x_fix = jnp.where(at_lo, lo, jnp.where(at_hi, hi, 0.0))
        Hm = jnp.where(fixed[..., :, None] | fixed[..., None, :], eye, H)
        rhs = jnp.where(fixed, x_fix, -(c + jnp.sum(H * x_fix[..., None, :], -1)))
        return jnp.where(fixed, x_fix, _gj_solve(Hm, rhs))

    pinned = lo >= hi  # an equality box (lo = hi): fixed from the start, never released

    def update(at_lo, at_hi, x):
        g = jnp.sum(H * x[..., None, :], -1) + c  # multiplier: g >= 0 at a lower bound, -g >= 0 at an upper
        free = ~(at_lo | at_hi)
        new_lo = pinned | (free & (x < lo)) | (at_lo & (g > 0.0))
        new_hi = ~pinned & ((free & (x > hi)) | (at_hi & (g < 0.0)))
        changed = jnp.any(new_lo != at_lo) | jnp.any(new_hi != at_hi)
        return new_lo, new_hi, changed

    def body(state):
        at_lo, at_hi, _, _, i = state
        x = solve_with(at_lo, at_hi)
        at_lo, at_hi, changed = update(at_lo, at_hi, x)
        return at_lo, at_hi, x, changed, i + 1

    none = jnp.zeros(c.shape, dtype=bool)
    x = solve_with(pinned, none)  # = _gj_solve(H, -c) when nothing is pinned
    at_lo, at_hi, changed = update(pinned, none, x)
    state = (at_lo, at_hi, x, changed, jnp.array(1))
    _, _, x, _, _ = jax.lax.while_loop(lambda s: s[3] & (s[4] < n_pass), body, state)
    return jnp.clip(x, lo, hi)


def step(m: mjx.Model, kn: Kin, p: Params, t: Targets, q: Float[Array, " nv"], n_pass: int = 8) -> Float[Array, " nv"]:
    """One Mink iteration (solve_ik + integrate) from q; returns the new q (pure).

    Kinematics come from `kn.chain` (`kinematics.chain_poses`, equal to MJX's FK); `m` is not
    read (kept for the signature). DOFs that move no frame have a diagonal block in H, so their
    box-QP solution is a clip of -c_j / H_jj exactly; the box QP proper runs on the rest.
    """
    ch = kn.chain
    nc, nv = len(ch.dofs), q.shape[-1]
    dofs = list(ch.dofs)
    other = [j for j in range(nv) if j not in set(dofs)]
    e, J = _errors_and_jacobians(ch, t, q)
    We = p.frame_cost * e  # (k, 6); Mink's weighted error is W(-e), its c = -(W(-e))^T WJ
    mu = jnp.sum(p.lm_damping * jnp.sum(We**2, axis=-1))
    diag = p.posture_cost**2 + p.damping_cost**2 + p.damping + mu
    cp = p.posture_cost**2 * (q - t.q_posture)
    big = jnp.asarray(1e30, q.dtype)  # unlimited DOFs: an inactive bound
    lo = jnp.where(jnp.isfinite(kn.q_lo), p.gamma * (kn.q_lo - q), -big)
    hi = jnp.where(jnp.isfinite(kn.q_hi), p.gamma * (kn.q_hi - q), big)
    take = lambda x, idx: kinematics._take(x, idx, -1)
    parts = {}
    if nc:
        WJ = (p.frame_cost[..., None] * J).reshape(-1, nc)  # (6k, nc)
        A = jnp.concatenate([WJ, We.reshape(-1, 1)], axis=1)
        HC = A.T @ A  # [WJ^T WJ, WJ^T We] in one matmul
        H = HC[:nc, :nc] + jnp.diag(take(diag, dofs))
        c = HC[:nc, nc] + take(cp, dofs)
        parts["chain"] = box_qp(H, c, take(lo, dofs), take(hi, dofs), n_pass)
    if other:
        parts["other"] = jnp.clip(-take(cp, other) / take(diag, other), take(lo, other), take(hi, other))
    dq = jnp.concatenate([parts[x] for x in ("chain", "other") if x in parts], axis=-1)
    order = np.argsort(np.asarray(dofs + other))  # back to DOF order (static)
    # In exact arithmetic q + dq stays inside the limits; the clip only removes rounding (1 ulp).
    return jnp.clip(q + take(dq, order), kn.q_lo, kn.q_hi)


@functools.partial(jax.jit, static_argnames=("n_iters", "n_pass"))
def solve(m: mjx.Model, kn: Kin, p: Params, t: Targets, q0: Float[Array, " nv"], n_iters: int, n_pass: int = 8):
    """`n_iters` Mink iterations from q0 (one problem; vmap it for batches). Returns q [nv].

    q0 is first projected into the joint limits (Mink would instead pull it back 95 % per
    iteration); from there every iterate stays inside.
    """
    q0 = jnp.clip(q0, kn.q_lo, kn.q_hi)
    return jax.lax.fori_loop(0, n_iters, lambda _, q: step(m, kn, p, t, q, n_pass), q0)
