"""Tip-pose retargeting between embodiments (paper §4.3 and supplement "IK Details").

- `src2trg(source, target, q_src_chunk, q_trg_now)`: every action of a chunk goes source qpos
  -> FK -> two tip poses -> IK on the target's two tips (`cloak_jax.ik`) -> the end-effector part
  overwritten from the model's gripper output g_hat.  [*b, H, nq_src] -> [*b, H, nq_trg]
- `trg2src(target, source, q_trg, q_src_prev)`: the observed target state goes target qpos -> FK
  -> tip positions -> IK on the source's two tips (position only), its gripper set analytically
  from the distance between the target's tips.  [*b, nq_trg] -> [*b, nq_src]
- `tip_residuals(a, q_a, b, q_b)`: how far b's tips are from a's (m) and from a's aligned tip
  orientations (rad), for either direction.

Task weights are the paper's table (`SRC2TRG`, `TRG2SRC`, Mink costs, unsquared):
  src2trg: tips position 1.0 / orientation 0.05; wrist orientation 0.1; damping 1.0 arm, 0.1
           end-effector; posture 1e-2 arm, 0 end-effector (target: the warm start);
           lm_damping 1.0 on every frame task.
  trg2src: tips position 1.0, orientation 0; wrist orientation 0.1; damping 1.0 arm, 1e3
           gripper; posture 1e-2 on every DOF (target: the warm start, gripper at its new g).

Conventions (flagged: they are choices the paper leaves open; each has an option):
- **Orientations go through the grasp frame.** Each robot's tip frames are its own (the
  Robotiq's right pad is flipped, the hand's fingertip frames point anywhere, the YAM's jaws
  open along its flange x), so every embodiment gets a grasp frame C(g) from its two tips (y
  along the tip line, z the approach; `Side`). b's flange is asked for the orientation that puts
  its grasp frame on a's: R_b_ee* = R_a_ee C_a(g_a) C_b(g_b)^T; b's tips for R_b_ee* R_ee_tip(g_b);
  the wrist regularizer pulls b's flange to R_b_ee* too (``wrist="matched"``), so tip positions,
  tip orientations and regularizer agree and a reachable target has a zero-residual solution.
  ``wrist="initial"`` anchors the wrist to its orientation at the warm start instead (the
  paper's wording; it costs ~1 cm of tip error per 30 deg the wrist turns, measured).
- **Fingers are set from g_hat, then the arm solves** (``fingers="set"``, default): the finger
  DOFs are pinned (their limits collapse to the set value) so the arm places the tips of the
  hand/gripper as it will be commanded. ``fingers="free"`` is the paper's literal order (the
  fingers are IK DOFs, then overwritten), which leaves the tips off by up to ~1.5 cm whenever the
  solver used finger motion that g cannot reproduce (measured on the UMI: asymmetric fingers).
- **g_hat -> end-effector** (``grip="width"``, default): the source jaw width at g_hat (distance
  between its tips) -> the target's g with that width, through the target's own opening mapping
  (`Embodiment.qpos`; for the hand: linear interpolation between its open and closed
  configurations). trg2src inverts the source's width(g) the same way (the paper's analytic
  gripper opening), so the directions are consistent. Widths outside a range clip to it.
  ``grip="g"`` passes g_hat through unchanged.
- **Warm start** (``chain=True``, default): step h of a chunk starts from step h-1's solution
  (step 0 from q_trg_now) under `lax.scan`; ``chain=False`` solves all steps from q_trg_now in
  parallel (vmapped over the chunk). Any batch of chunks is vmapped.

Everything inside is jitted once per (source, target, direction, options): host wrappers here
validate concrete input (two tips, joint dimensions, NaN) and build the `Plan` tables.
Shapes: ``*b`` batch of chunks, ``H`` chunk length, ``nq_s``/``nq_t`` source/target qpos.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float

from cloak_jax import ik, lie
from cloak_jax._mjx import mjx
from cloak_jax import transforms as tf
from cloak_jax.robots import Embodiment

__all__ = ["Weights", "SRC2TRG", "TRG2SRC", "src2trg", "trg2src", "tip_residuals", "TipResiduals", "plan",
           "mount_at_home", "check_options", "resolve_device"]


@dataclasses.dataclass(frozen=True)
class Weights:
    """Mink task costs of one retargeting direction (the paper's supplement table)."""

    tip_pos: float  # FrameTask position cost of each of the two tips
    tip_ori: float  # FrameTask orientation cost of each tip
    wrist_ori: float  # orientation-only FrameTask on the flange, (target: see `wrist` option)
    lm_damping: float  # Levenberg-Marquardt damping of every FrameTask (Mink's definition)
    damping_arm: float  # DampingTask cost on arm DOFs
    damping_ee: float  # DampingTask cost on end-effector (finger) DOFs
    posture_arm: float  # PostureTask cost on arm DOFs
    posture_ee: float  # PostureTask cost on end-effector DOFs
    n_iters: int = 60  # LM iterations per solve (fixed budget; see docs/benchmarks.md)


SRC2TRG = Weights(tip_pos=1.0, tip_ori=0.05, wrist_ori=0.1, lm_damping=1.0, damping_arm=1.0, damping_ee=0.1, posture_arm=1e-2, posture_ee=0.0)
TRG2SRC = Weights(tip_pos=1.0, tip_ori=0.0, wrist_ori=0.1, lm_damping=1.0, damping_arm=1.0, damping_ee=1e3, posture_arm=1e-2, posture_ee=1e-2)

_N_WIDTH = 129  # samples of each gripper's width(g) table


# ----------------------------------------------------------------------------- host-side tables


class Side(NamedTuple):
    """One embodiment's arrays for retargeting (frames: tip_left, tip_right, flange).

    Tables over g (``G`` samples): the opening mapping width(g) and the *grasp frame* C(g) in the
    flange frame: y from the right tip to the left tip, z the approach (flange origin -> tip
    midpoint, orthogonal to y), x = y cross z. Below 1 cm of width (tips nearly touching, y
    undefined) the frame of the last wider sample is kept.
    """

    kin: ik.Kin
    g_grid: Float[Array, " G"]  # g samples, ascending in [0, 1]
    width: Float[Array, " G"]  # tip distance (m) at each g
    C_ee_grasp: Float[Array, "G 3 3"]  # grasp frame in the flange frame at each g
    R_ee_tip: Float[Array, "G 2 3 3"]  # tip rotations in the flange frame at each g
    ee_dofs: Float[Array, " nv"]  # 1 on end-effector (finger) DOFs, 0 on arm DOFs
    g_a: Float[Array, " nq"]  # gripper_q(0) on linear finger joints (0 elsewhere)
    g_b: Float[Array, " nq"]  # gripper_q(1) - gripper_q(0) there (0 elsewhere): q = a + g b


_MIN_GRASP_WIDTH = 0.01  # m; below it the tip line is too short to define the grasp frame


def _check_two_tips(emb: Embodiment) -> None:
    tips = tuple(getattr(emb, "tip_sites", ()))
    m = emb.mj_model
    missing = [s for s in tips if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) < 0]
    if len(tips) != 2 or missing:
        raise ValueError(
            f"{emb.name}: retargeting needs exactly two tip sites (left, right as seen in the wrist "
            f"image); got tip_sites={tips}{', missing in the model: ' + str(missing) if missing else ''}. "
            f"Add a [tips] section with left and right to its robots/*.toml"
        )


@functools.lru_cache(maxsize=None)
def side(emb: Embodiment) -> Side:
    """Build (once per embodiment) the tables `src2trg`/`trg2src` need."""
    _check_two_tips(emb)
    m = emb.mj_model
    frames = [("site", emb.tip_sites[0]), ("site", emb.tip_sites[1]), ("body", emb.ee_body)]
    kn = ik.kin(m, frames)
    d = mujoco.MjData(m)
    tips = [m.site(s).id for s in emb.tip_sites]
    ee = m.body(emb.ee_body).id
    g_grid = np.linspace(0.0, 1.0, _N_WIDTH)
    width = np.zeros_like(g_grid)
    C = np.zeros((len(g_grid), 3, 3))
    R_ee_tip = np.zeros((len(g_grid), 2, 3, 3))
    for i, g in enumerate(g_grid):
        d.qpos[:] = np.asarray(emb.qpos(emb.arm_home(), g), np.float64)
        mujoco.mj_kinematics(m, d)
        R_ee, p_ee = d.xmat[ee].reshape(3, 3), d.xpos[ee]
        p = np.stack([R_ee.T @ (d.site_xpos[t] - p_ee) for t in tips])  # tips in the flange frame
        R_ee_tip[i] = [R_ee.T @ d.site_xmat[t].reshape(3, 3) for t in tips]
        width[i] = np.linalg.norm(p[0] - p[1])
        if width[i] < _MIN_GRASP_WIDTH and i > 0:
            C[i] = C[i - 1]
            continue
        y = (p[0] - p[1]) / width[i]
        z = 0.5 * (p[0] + p[1])
        z = z - (z @ y) * y
        z /= np.linalg.norm(z)
        C[i] = np.stack([np.cross(y, z), y, z], axis=1)
    if not np.all(np.diff(width) < 0):
        raise ValueError(f"{emb.name}: the tip distance must fall strictly as g goes 0 -> 1 (open -> closed); check [gripper]")
    nq = m.nq
    ee_dofs = np.ones(m.nv)
    ee_dofs[emb.arm_qadr] = 0.0  # hinge/slide only (ik.kin checks), so qpos address == dof address
    a = np.asarray(emb.gripper_q(0.0), np.float64)
    b = np.asarray(emb.gripper_q(1.0), np.float64) - a
    linear = np.abs(np.asarray(emb.gripper_q(0.5), np.float64) - (a + 0.5 * b)) < 1e-9
    g_a, g_b = np.zeros(nq), np.zeros(nq)
    g_a[emb.gripper_qadr[linear]] = a[linear]
    g_b[emb.gripper_qadr[linear]] = b[linear]
    if not np.any(np.abs(g_b) > 0):
        raise ValueError(f"{emb.name}: no finger joint is linear in g, so g cannot be read back from qpos")
    return Side(kn, g_grid, width, C, R_ee_tip, ee_dofs, g_a, g_b)


def _params(emb: Embodiment, w: Weights) -> ik.Params:
    s = side(emb)
    fc = np.array([[w.tip_pos] * 3 + [w.tip_ori] * 3] * 2 + [[0.0] * 3 + [w.wrist_ori] * 3])
    ee = s.ee_dofs
    return ik.params(
        3,
        emb.mj_model.nv,
        fc,
        w.lm_damping,
        posture_cost=np.where(ee > 0, w.posture_ee, w.posture_arm),
        damping_cost=np.where(ee > 0, w.damping_ee, w.damping_arm),
    )


class Plan(NamedTuple):
    """Arrays of one direction a -> b: the two sides and b's IK weights."""

    a: Side
    b: Side
    params: ik.Params


def plan(a: Embodiment, b: Embodiment, weights: Weights) -> Plan:
    """Tables for retargeting a's tips onto b with `weights` (host; cheap after the first call)."""
    return Plan(side(a), side(b), _params(b, weights))


# ----------------------------------------------------------------------------- pure kernels


def g_of_q(s: Side, q: Float[Array, " nq"]) -> Float[Array, ""]:
    """The gripper scalar g in [0, 1] that qpos q carries (least squares over linear finger joints)."""
    return jnp.clip(jnp.sum((q - s.g_a) * s.g_b) / jnp.sum(s.g_b**2), 0.0, 1.0)


def width_of_g(s: Side, g):
    return jnp.interp(g, s.g_grid, s.width)


def g_of_width(s: Side, width):
    """Inverse of the opening mapping (width falls with g; outside its range it clips)."""
    return jnp.interp(width, s.width[::-1], s.g_grid[::-1])


def _at(s: Side, g):
    """Index of the table sample nearest g."""
    return jnp.round(jnp.clip(g, 0.0, 1.0) * (s.g_grid.shape[0] - 1)).astype(jnp.int32)


def tip_targets(pl: Plan, fa: ik.Frames, g_a, g_b) -> tuple[Float[Array, "3 3"], Float[Array, "3 3 3"]]:
    """Targets for b's frames (tip_left, tip_right, flange) from a's frames at gripper g_a.

    Positions: a's tip positions (the flange row is a placeholder: its position cost is 0).
    Rotations: b's tips and flange as they sit when b's grasp frame (at g_b) has a's grasp
    frame's orientation (at g_a).
    """
    R_grasp = fa.rot[2] @ pl.a.C_ee_grasp[_at(pl.a, g_a)]
    R_ee = R_grasp @ pl.b.C_ee_grasp[_at(pl.b, g_b)].T
    rot = jnp.concatenate([jnp.einsum("ij,tjk->tik", R_ee, pl.b.R_ee_tip[_at(pl.b, g_b)]), R_ee[None]], axis=0)
    return fa.pos, rot


def in_base(fr: ik.Frames, T_a_b: Float[Array, "4 4"]) -> ik.Frames:
    """a's frames (a's base coordinates) in b's base coordinates, b's base sitting at T_a_b in a's
    (positions and rotations; the Jacobians are left as they are: only b's own are used)."""
    R, t = T_a_b[:3, :3], T_a_b[:3, 3]
    return fr._replace(pos=(fr.pos - t) @ R, rot=jnp.einsum("ji,kjl->kil", R, fr.rot))


def _solve_one(ma, mb, pl: Plan, q_a, q_b0, g_b, n_iters: int, wrist: str, fingers: str, q_wrist, T_a_b):
    """IK of b's tips onto a's tips at q_a, from q_b0 (also the posture target); b's qpos.
    T_a_b: b's base pose in a's base frame (identity: the same base).

    fingers="set": b's finger DOFs are pinned at q_b0's values (their limits collapse to that
    value, so the exact box step never moves them) and only the arm solves. wrist="initial":
    the wrist regularizer keeps b's flange orientation at q_wrist (default q_b0).
    """
    pos, rot = tip_targets(pl, in_base(ik.frames(ma, pl.a.kin, q_a), T_a_b), g_of_q(pl.a, q_a), g_b)
    if wrist == "initial":  # the wrist regularizer keeps b's initial wrist orientation instead
        rot = rot.at[2].set(ik.frames(mb, pl.b.kin, q_b0 if q_wrist is None else q_wrist).rot[2])
    kn = pl.b.kin
    if fingers == "set":
        pin = pl.b.ee_dofs > 0
        kn = kn._replace(q_lo=jnp.where(pin, q_b0, kn.q_lo), q_hi=jnp.where(pin, q_b0, kn.q_hi))
    t = ik.Targets(pos=pos, rot=rot, q_posture=q_b0)
    return ik.solve(kn, pl.params, t, q_b0, n_iters=n_iters)


def _set_gripper(emb: Embodiment, q, g):
    """Overwrite q's fingers from g through `emb`'s own mapping (arm joints kept)."""
    arm = q[jnp.asarray(emb.arm_qadr)]
    return emb.qpos(arm, g).astype(q.dtype)


# ----------------------------------------------------------------------------- jitted cores


@functools.partial(jax.jit, static_argnames=("src", "trg", "n_iters", "grip", "chain", "wrist", "fingers"))
def _src2trg_core(ms, mt, pl: Plan, q_src_chunk, q_trg_now, T_st, *, src, trg, n_iters, grip, chain, wrist, fingers):
    """[H, nq_s], [nq_t] -> [H, nq_t] for one chunk."""
    g_hat = jax.vmap(lambda q: g_of_q(pl.a, q))(q_src_chunk)  # (H,)
    g_trg = g_of_width(pl.b, width_of_g(pl.a, g_hat)) if grip == "width" else g_hat

    def solve(q_a, q_b0, g):
        if fingers == "set":
            q_b0 = _set_gripper(trg, q_b0, g)
        # wrist="initial": the chunk's initial wrist (q_trg_now), also when chained
        return _set_gripper(trg, _solve_one(ms, mt, pl, q_a, q_b0, g, n_iters, wrist, fingers, q_trg_now, T_st), g)

    if chain:  # each step warm-starts from the previous step's solution

        def body(q_prev, x):
            q = solve(*x[:1], q_prev, x[1])
            return q, q

        return jax.lax.scan(body, q_trg_now, (q_src_chunk, g_trg))[1]
    return jax.vmap(solve, in_axes=(0, None, 0))(q_src_chunk, q_trg_now, g_trg)


@functools.partial(jax.jit, static_argnames=("src", "trg", "n_iters", "grip", "wrist", "fingers"))
def _trg2src_core(mt, ms, pl: Plan, q_trg, q_src_prev, T_ts, *, src, trg, n_iters, grip, wrist, fingers):
    """[nq_t], [nq_s] -> [nq_s]; here plan a = target (tips measured), b = source (solved)."""
    if grip == "width":  # the measured distance between the target's tips (FK), not a g read off its joints
        tips = ik.frames(mt, pl.a.kin, q_trg).pos
        g_src = g_of_width(pl.b, jnp.linalg.norm(tips[0] - tips[1]))
    else:
        g_src = g_of_q(pl.a, q_trg)
    q0 = _set_gripper(src, q_src_prev, g_src)  # gripper at its analytic opening from the start
    return _set_gripper(src, _solve_one(mt, ms, pl, q_trg, q0, g_src, n_iters, wrist, fingers, None, T_ts), g_src)


# ----------------------------------------------------------------------------- host wrappers


def _dtype():
    """The host dtype of the inputs a call hands its jitted function (numpy: no conversion op)."""
    return np.float64 if jax.config.jax_enable_x64 else np.float32


@functools.lru_cache(maxsize=64)
def _batched(core, a: Embodiment, b: Embodiment, weights: Weights, x64: bool, options: tuple, device=None):
    """`core` vmapped over a leading batch and jitted, once per (direction, a, b, weights,
    options, precision, device): plan a -> b cast and placed once and both MJX models closed
    over, so a call transfers and flattens only its own arrays. (Before, every call rebuilt and
    cast the plan and flattened two MJX models into a vmap of the core: ~25-35 ms of host time
    per call on the 2-core CPU, several times the solve itself; docs/benchmarks.md.)
    device: where the solve runs (None: JAX's default device; the plan and models are put there)."""
    pl = ik.cast(plan(a, b, weights), jnp.float64 if x64 else jnp.float32)
    if device is None:
        ma, mb = a.mjx_model, b.mjx_model  # built (cached) outside any trace
    else:
        pl = jax.device_put(pl, device)
        with jax.ensure_compile_time_eval():
            ma, mb = (mjx.put_model(e.mj_model, device=device) for e in (a, b))
    kw = dict(options)
    return jax.jit(lambda qa, qb, T: jax.vmap(lambda x, y: core(ma, mb, pl, x, y, T, **kw))(qa, qb))


def resolve_device(device):
    """None | a jax.Device | a platform name ("cpu", "gpu") -> the device retargeting runs on
    (None: JAX's default); an unknown platform raises ValueError naming the choices."""
    if device is None or isinstance(device, jax.Device):
        return device
    if isinstance(device, str):
        try:
            return jax.devices(device)[0]
        except RuntimeError as e:
            raise ValueError(f"retargeting device {device!r}: no such platform here ({e}); use 'cpu', "
                             f"a platform jax.devices() lists, or None for JAX's default") from None
    raise TypeError(f"device must be None, a jax.Device or a platform name like 'cpu', got {type(device).__name__}")


def _run(f, device, *args):
    """f(*args), the numpy inputs placed on `device` first (None: left to JAX's default)."""
    return f(*(args if device is None else jax.device_put(args, device)))


def _check(emb: Embodiment, q, what: str, lead: str) -> np.ndarray:
    q = np.asarray(q)
    if q.ndim == 0 or q.shape[-1] != emb.nq:
        raise ValueError(
            f"{what}: expected {lead}{emb.nq}] qpos of {emb.name} ({len(emb.arm_joints)} arm + "
            f"{len(emb.gripper_joints)} finger joints, built by Embodiment.qpos), got shape {q.shape}"
        )
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{what}: contains NaN or inf at indices {np.argwhere(~np.isfinite(q))[:3].tolist()}; pass finite joint values")
    return q


def _check_T(T, what: str) -> np.ndarray:
    """A rigid 4x4 base pose, the target's base in the source's base frame (None: identity)."""
    return np.eye(4) if T is None else tf.check_rigid(T, what, batched=False)


def _grasp_pose(emb: Embodiment, q) -> tuple[np.ndarray, np.ndarray]:
    """(R, p) of emb's grasp frame (`Side`) at qpos q, in its base frame (host, MuJoCo)."""
    s = side(emb)
    m, d = emb.mj_model, mujoco.MjData(emb.mj_model)
    d.qpos[:] = np.asarray(q, np.float64)
    mujoco.mj_kinematics(m, d)
    ee = m.body(emb.ee_body).id
    C = np.asarray(s.C_ee_grasp)[int(_at(s, g_of_q(s, d.qpos)))]
    p = 0.5 * (d.site_xpos[m.site(emb.tip_sites[0]).id] + d.site_xpos[m.site(emb.tip_sites[1]).id])
    return d.xmat[ee].reshape(3, 3) @ C, p


def mount_at_home(source: Embodiment, target: Embodiment, q_src=None, q_trg=None) -> np.ndarray:
    """T_src_trg [4, 4] that places the target's base (upright, turned about the vertical only)
    so that its grasp frame at q_trg coincides with the source's at q_src (default: both arms at
    home, grippers open): the target's workspace centred where the source's data was recorded.
    The yaw is the best fit of the two grasp orientations about z; the tip midpoints coincide."""
    _common(source, target)
    q_src = source.qpos(source.arm_home(), 0.0) if q_src is None else _check(source, q_src, "mount_at_home q_src", "[")
    q_trg = target.qpos(target.arm_home(), 0.0) if q_trg is None else _check(target, q_trg, "mount_at_home q_trg", "[")
    (Ra, pa), (Rb, pb) = _grasp_pose(source, q_src), _grasp_pose(target, q_trg)
    M = Ra @ Rb.T
    yaw = np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = pa - T[:3, :3] @ pb
    return T


def check_options(grip: str = "width", wrist: str = "matched", fingers: str = "set") -> None:
    """Raise ValueError naming the choices unless grip / wrist / fingers are valid options."""
    if fingers not in ("set", "free"):
        raise ValueError(f"fingers must be 'set' (fingers from g, arm-only IK) or 'free' (fingers solved, then overwritten), got {fingers!r}")
    if grip not in ("width", "g"):
        raise ValueError(f"grip must be 'width' (match jaw widths) or 'g' (pass g_hat through), got {grip!r}")
    if wrist not in ("matched", "initial"):
        raise ValueError(f"wrist must be 'matched' (the other robot's aligned wrist) or 'initial' (the start's), got {wrist!r}")


def _common(source: Embodiment, target: Embodiment):
    for e in (source, target):
        if not isinstance(e, Embodiment):
            raise TypeError(f"expected an Embodiment (cloak_jax.robots.load(name)), got {type(e).__name__}")
        _check_two_tips(e)


def src2trg(
    source: Embodiment,
    target: Embodiment,
    q_src_chunk: Float[Array, "*b H nq_s"],
    q_trg_now: Float[Array, "*b nq_t"],
    *,
    weights: Weights = SRC2TRG,
    grip: str = "width",
    chain: bool = True,
    wrist: str = "matched",
    fingers: str = "set",
    T_src_trg: Float[Array, "4 4"] | None = None,
    device=None,
) -> Float[Array, "*b H nq_t"]:
    """Retarget a chunk of source actions (full qpos) onto the target, from its current qpos.

    Options (module docstring): grip "width" | "g", chain, wrist "matched" | "initial",
    fingers "set" | "free"; `weights.n_iters` LM iterations per step. Leading batch `*b` of
    chunks is vmapped. Joint limits hold on every returned qpos; unreachable tips give the
    best-effort solution (see `tip_residuals`), never NaN. T_src_trg: the target's base pose in
    the source's base frame (None: the same base, right for end-effectors on the source's arm;
    another arm needs its mounting, e.g. `mount_at_home`). device: where the solve runs (None:
    JAX's default; "cpu" or a jax.Device, e.g. the host CPU beside a GPU that runs the model: the
    solve's sequential LM iterations on small matrices are latency-bound on a GPU).
    """
    _common(source, target)
    check_options(grip, wrist, fingers)
    qs = _check(source, q_src_chunk, "src2trg q_src_chunk", "[*b, H, ")
    qt = _check(target, q_trg_now, "src2trg q_trg_now", "[*b, ")
    if qs.ndim < 2:
        raise ValueError(f"src2trg q_src_chunk: expected [*b, H, {source.nq}] (a chunk of H steps), got shape {qs.shape}")
    if qs.shape[:-2] != qt.shape[:-1]:
        raise ValueError(f"src2trg: batch shapes differ: q_src_chunk {qs.shape} vs q_trg_now {qt.shape}")
    batch, H = qs.shape[:-2], qs.shape[-2]
    dt = _dtype()
    T = np.asarray(_check_T(T_src_trg, "src2trg T_src_trg"), dt)
    opts = (("src", source), ("trg", target), ("n_iters", weights.n_iters), ("grip", grip), ("chain", bool(chain)),
            ("wrist", wrist), ("fingers", fingers))
    dev = resolve_device(device)
    f = _batched(_src2trg_core, source, target, weights, dt == np.float64, opts, dev)
    out = _run(f, dev, np.asarray(qs.reshape((-1, H, source.nq)), dt), np.asarray(qt.reshape((-1, target.nq)), dt), T)
    return out.reshape(batch + (H, target.nq))


def trg2src(
    target: Embodiment,
    source: Embodiment,
    q_trg: Float[Array, "*b nq_t"],
    q_src_prev: Float[Array, "*b nq_s"],
    *,
    weights: Weights = TRG2SRC,
    grip: str = "width",
    wrist: str = "matched",
    fingers: str = "set",
    T_src_trg: Float[Array, "4 4"] | None = None,
    device=None,
) -> Float[Array, "*b nq_s"]:
    """The source qpos whose tips sit at the target's tips (the policy's state input).
    T_src_trg: the target's base pose in the source's base frame; device: as for `src2trg`."""
    _common(source, target)
    check_options(grip, wrist, fingers)
    qt = _check(target, q_trg, "trg2src q_trg", "[*b, ")
    qs = _check(source, q_src_prev, "trg2src q_src_prev", "[*b, ")
    if qs.shape[:-1] != qt.shape[:-1]:
        raise ValueError(f"trg2src: batch shapes differ: q_trg {qt.shape} vs q_src_prev {qs.shape}")
    batch = qt.shape[:-1]
    dt = _dtype()
    T = np.asarray(np.linalg.inv(_check_T(T_src_trg, "trg2src T_src_trg")), dt)  # source base in the target's
    opts = (("src", source), ("trg", target), ("n_iters", weights.n_iters), ("grip", grip), ("wrist", wrist),
            ("fingers", fingers))
    dev = resolve_device(device)
    f = _batched(_trg2src_core, target, source, weights, dt == np.float64, opts, dev)
    out = _run(f, dev, np.asarray(qt.reshape((-1, target.nq)), dt), np.asarray(qs.reshape((-1, source.nq)), dt), T)
    return out.reshape(batch + (source.nq,))


class TipResiduals(NamedTuple):
    pos: Float[Array, "*b 2"]  # |p_b_tip - p_a_tip| per tip (m), left then right
    rot: Float[Array, "*b 2"]  # geodesic angle to the aligned tip orientation (rad)


def _residuals_core(ma, mb, pl: Plan, qa, qb, T_a_b) -> TipResiduals:
    """Tip errors of b at qb against a's tips at qa (one pair)."""
    pos, rot = tip_targets(pl, in_base(ik.frames(ma, pl.a.kin, qa), T_a_b), g_of_q(pl.a, qa), g_of_q(pl.b, qb))
    fb = ik.frames(mb, pl.b.kin, qb)
    dp = jnp.linalg.norm(fb.pos[:2] - pos[:2], axis=-1)
    dr = jnp.linalg.norm(lie.so3_log(jnp.swapaxes(fb.rot[:2], -1, -2) @ rot[:2]), axis=-1)
    return TipResiduals(dp, dr)


def tip_residuals(a: Embodiment, q_a: Float[Array, "*b nq_a"], b: Embodiment, q_b: Float[Array, "*b nq_b"],
                  T_a_b: Float[Array, "4 4"] | None = None, device=None) -> TipResiduals:
    """Tip errors of b at q_b against a's tips at q_a (either direction; batch shapes must match).
    T_a_b: b's base pose in a's base frame (None: the same base); device: as for `src2trg`."""
    _common(a, b)
    qa = _check(a, q_a, "tip_residuals q_a", "[*b, ")
    qb = _check(b, q_b, "tip_residuals q_b", "[*b, ")
    if qa.shape[:-1] != qb.shape[:-1]:
        raise ValueError(f"tip_residuals: batch shapes differ: {qa.shape} vs {qb.shape}")
    dt = _dtype()
    batch = qa.shape[:-1]
    dev = resolve_device(device)
    f = _batched(_residuals_core, a, b, SRC2TRG, dt == np.float64, (), dev)
    r = _run(f, dev, np.asarray(qa.reshape(-1, a.nq), dt), np.asarray(qb.reshape(-1, b.nq), dt),
             np.asarray(_check_T(T_a_b, "tip_residuals T_a_b"), dt))
    return TipResiduals(*(x.reshape(batch + (2,)) for x in r))
