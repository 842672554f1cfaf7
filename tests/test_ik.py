"""cloak_jax.ik against independent references: Mink (the solver it replaces, run by
`ik.mink_solve`, also the Mink side of experiments/bench_ik.py), daqp (the box QP), MuJoCo's
mj_jacSite / mj_jacBody, and finite differences. The Lie-group pieces (SE(3) log and jlog against
Mink) are tested in tests/test_lie.py.

Parity runs in float64 (`jax.enable_x64` inside each test). YAM cases skip without the `yam`
extra (`_yam.load`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jax import enable_x64

import _yam
from cloak_jax import ik, robots
from cloak_jax.ik import mink_solve
from mj_reference import frame_reference

FRAMES_SRC2TRG_COST = np.array([[1, 1, 1, 0.05, 0.05, 0.05], [1, 1, 1, 0.05, 0.05, 0.05], [0, 0, 0, 0.1, 0.1, 0.1]])


# ----------------------------------------------------------------------------- fixtures


def _problem(name: str, rng: np.random.Generator, spread: float = 0.3):
    """src2trg-weighted problem on `name`: tips of a random reachable pose, start nearby."""
    emb = _yam.load(name)  # robots.load, or a skip naming the extra for the YAM
    m = emb.mj_model
    frames = [("site", emb.tip_sites[0]), ("site", emb.tip_sites[1]), ("body", emb.ee_body)]
    kn = ik.kin(m, frames)
    arm = np.zeros(m.nv, bool)
    arm[emb.arm_qadr] = True
    p = ik.params(3, m.nv, FRAMES_SRC2TRG_COST, 1.0, np.where(arm, 1e-2, 0.0), np.where(arm, 1.0, 0.1))
    a_goal = emb.random_arm_q(rng, 1, margin=0.2)[0]
    q_goal = np.asarray(emb.qpos(a_goal, rng.uniform()), np.float64)
    a0 = np.clip(a_goal + rng.normal(0.0, spread, a_goal.shape), emb.arm_range[:, 0], emb.arm_range[:, 1])
    q0 = np.asarray(emb.qpos(a0, rng.uniform()), np.float64)
    d = mujoco.MjData(m)
    d.qpos[:] = q_goal
    mujoco.mj_kinematics(m, d)
    d0 = mujoco.MjData(m)
    d0.qpos[:] = q0
    mujoco.mj_kinematics(m, d0)
    tips = [m.site(s).id for s in emb.tip_sites]
    ee = m.body(emb.ee_body).id
    pos = np.stack([d.site_xpos[tips[0]], d.site_xpos[tips[1]], d0.xpos[ee]])
    rot = np.stack([d.site_xmat[tips[0]].reshape(3, 3), d.site_xmat[tips[1]].reshape(3, 3), d0.xmat[ee].reshape(3, 3)])
    return emb, frames, kn, p, ik.Targets(pos, rot, q0), q0, q_goal


def _f64(*trees):
    return [ik.cast(t, jnp.float64) for t in trees]


def _mjx64(emb):
    """A float64 MJX model (call inside `enable_x64`): `emb.mjx_model` is cached in whatever
    precision was active when first built, float32 if another test got there first."""
    from mujoco import mjx

    return mjx.put_model(emb.mj_model)


# ----------------------------------------------------------------------------- Jacobians


@pytest.mark.parametrize("name", ["franka_umi", "franka_hand", "yam", "franka_robotiq"])
def test_frame_jacobians_match_mujoco(name):
    """Analytic jacp/jacr of every frame == mj_jacSite / mj_jacBody at random configurations."""
    rng = np.random.default_rng(2)
    emb, frames, kn, p, t, q0, _ = _problem(name, rng)
    m = emb.mj_model
    d = mujoco.MjData(m)
    with enable_x64(True):
        (kn64,) = _f64(kn)
        f = jax.jit(ik.frames)(_mjx64(emb), kn64, jnp.asarray(q0))
        d.qpos[:] = q0
        for k, (kind, nm) in enumerate(frames):
            _, _, jp, jr = frame_reference(m, d, kind, nm)
            np.testing.assert_allclose(np.asarray(f.jacp[k]), jp, atol=1e-10)
            np.testing.assert_allclose(np.asarray(f.jacr[k]), jr, atol=1e-10)


@pytest.mark.parametrize("name", ["franka_umi", "franka_hand"])
def test_error_jacobian_matches_finite_differences(name):
    """d e_k / d q (Mink's frame-task Jacobian) == central differences of the SE(3) log error."""
    rng = np.random.default_rng(3)
    emb, frames, kn, p, t, q0, _ = _problem(name, rng)
    with enable_x64(True):
        kn64, t64 = _f64(kn, t)
        m = _mjx64(emb)

        def err(q):
            return ik.frame_errors(ik.frames(m, kn64, q), t64.pos, t64.rot)

        e_fn = jax.jit(lambda q: err(q)[0])
        _, J = jax.jit(err)(jnp.asarray(q0))
        h = 1e-6
        cols = []
        for j in range(len(q0)):
            dq = np.zeros_like(q0)
            dq[j] = h
            cols.append((np.asarray(e_fn(jnp.asarray(q0 + dq))) - np.asarray(e_fn(jnp.asarray(q0 - dq)))) / (2 * h))
        J_fd = np.stack(cols, axis=-1)  # (k, 6, nv)
        np.testing.assert_allclose(np.asarray(J), J_fd, atol=1e-5)


def test_fused_frame_terms_equal_the_definitions():
    """The loop's fused e, J (chain FK, closed forms, `ik.fused`) == `ik.frame_errors` on MJX's FK
    and `cloak_jax.lie` (float64), at generic, tiny (series branches, Mink's cut-off) and
    near-pi rotation errors."""
    from scipy.spatial.transform import Rotation

    from cloak_jax.ik.fused import errors_and_jacobians

    rng = np.random.default_rng(10)
    emb, frames, kn, p, t, q0, _ = _problem("franka_umi", rng)
    dofs = list(kn.chain.dofs)
    with enable_x64(True):
        kn64, t64 = _f64(kn, t)
        f0 = jax.jit(ik.frames)(_mjx64(emb), kn64, jnp.asarray(q0))
        fused, ref = jax.jit(errors_and_jacobians), jax.jit(ik.frame_errors)
        for angle in (None, 1e-9, 1e-4, 1.0, np.pi - 1e-4):
            if angle is None:
                tt = t64
            else:  # the frames at q0 turned by `angle` about random axes and moved a few cm
                axes = rng.normal(size=(3, 3))
                dR = Rotation.from_rotvec(angle * axes / np.linalg.norm(axes, axis=-1, keepdims=True)).as_matrix()
                tt = t64._replace(pos=f0.pos + rng.normal(0.0, 0.03, (3, 3)), rot=f0.rot @ jnp.asarray(dR))
            e, J = fused(kn64.chain, tt, jnp.asarray(q0))
            e_ref, J_ref = ref(f0, tt.pos, tt.rot)
            np.testing.assert_allclose(np.asarray(e), np.asarray(e_ref), atol=1e-10)
            np.testing.assert_allclose(np.asarray(J), np.asarray(J_ref)[..., dofs], atol=1e-9)


# ----------------------------------------------------------------------------- the box QP


def test_box_qp_matches_daqp():
    import qpsolvers

    rng = np.random.default_rng(4)
    with enable_x64(True):
        f = jax.jit(ik.box_qp)
        n_active = 0
        for n in (7, 9, 17):
            for _ in range(10):
                A = rng.normal(size=(n, n))
                H = A @ A.T / n + 0.05 * np.eye(n)
                c = rng.normal(size=n)
                lo, hi = -rng.uniform(0.0, 0.5, n), rng.uniform(0.0, 0.5, n)
                ref = qpsolvers.solve_qp(H, c, lb=lo, ub=hi, solver="daqp")
                x = np.asarray(f(jnp.asarray(H), jnp.asarray(c), jnp.asarray(lo), jnp.asarray(hi)))
                np.testing.assert_allclose(x, ref, atol=1e-8)
                assert np.all(x >= lo) and np.all(x <= hi)
                n_active += int(np.sum(np.isclose(ref, lo) | np.isclose(ref, hi)))
        assert n_active > 20  # the cases exercise the active set, not only the interior


def test_box_qp_with_pinned_dofs_matches_daqp():
    """DOFs with lo = hi (retarget's fingers="set" pins the fingers so) stay fixed from the first
    pass: a pinned DOF released on a multiplier sign flip would spend the pass budget."""
    import qpsolvers

    rng = np.random.default_rng(0)  # 2 of these 240 ended 3e-4 .. 4e-3 off when pins were released
    n = 23
    with enable_x64(True):
        f = jax.jit(ik.box_qp)
        worst = 0.0
        for _ in range(240):
            A = rng.normal(size=(n, n))
            H = A @ A.T / n + 0.05 * np.eye(n)
            c = rng.normal(size=n)
            lo, hi = -rng.uniform(0.0, 0.3, n), rng.uniform(0.0, 0.3, n)
            pin = rng.random(n) < 0.5
            lo[pin] = hi[pin] = 0.0
            ref = qpsolvers.solve_qp(H, c, lb=lo, ub=hi, solver="daqp")
            x = np.asarray(f(jnp.asarray(H), jnp.asarray(c), jnp.asarray(lo), jnp.asarray(hi)))
            assert np.all(x[pin] == 0.0)
            worst = max(worst, float(np.abs(x - ref).max()))
        assert worst < 1e-8, f"box QP off daqp by {worst:.2e}"


def test_box_qp_is_not_clipping():
    """A coupled H where clipping the unconstrained step is wrong; the active set is right."""
    H = np.array([[1.0, 0.9], [0.9, 1.0]])
    c = np.array([-2.0, 0.0])
    lo, hi = np.array([-1.0, -1.0]), np.array([0.5, 1.0])
    with enable_x64(True):
        x = np.asarray(ik.box_qp(*map(jnp.asarray, (H, c, lo, hi))))
    # x0 at its bound 0.5, then x1 minimizes 1/2 x1^2 + 0.9 * 0.5 x1 -> -0.45
    np.testing.assert_allclose(x, [0.5, -0.45], atol=1e-12)
    clipped = np.clip(np.linalg.solve(H, -c), lo, hi)
    assert np.abs(clipped - x).max() > 0.5


# ----------------------------------------------------------------------------- parity with Mink


@pytest.mark.parametrize("name", ["franka_umi", "franka_hand", "yam"])
def test_iterates_match_mink(name):
    """Same tasks, same start, 25 iterations: our q equals Mink's (float64), limits included."""
    rng = np.random.default_rng(5)
    for _ in range(3):
        emb, frames, kn, p, t, q0, _ = _problem(name, rng, spread=0.6)
        q_ref = mink_solve(emb.mj_model, frames, p, t, q0, n_iters=25)
        with enable_x64(True):
            kn64, p64, t64 = _f64(kn, p, t)
            q = np.asarray(ik.solve(kn64, p64, t64, jnp.asarray(q0), n_iters=25))
        np.testing.assert_allclose(q, q_ref, atol=1e-8)


def test_converged_objective_and_errors_match_mink():
    """Run both to convergence: objective <= Mink's + 1 %, tips <= 1 mm wherever Mink's are."""
    rng = np.random.default_rng(6)
    # jitted (the same functions): called eagerly, the MJX FK inside them runs op by op, each op
    # its own small compile and dispatch; jitted, each is one program per embodiment
    objective, residuals = jax.jit(ik.objective), jax.jit(ik.residuals)
    for name in ("franka_umi", "franka_hand"):
        for _ in range(2):
            emb, frames, kn, p, t, q0, _ = _problem(name, rng, spread=0.1)
            q_ref = mink_solve(emb.mj_model, frames, p, t, q0, n_iters=150)
            with enable_x64(True):
                kn64, p64, t64 = _f64(kn, p, t)
                m = _mjx64(emb)
                q = ik.solve(kn64, p64, t64, jnp.asarray(q0), n_iters=150)
                f_ours = float(objective(m, kn64, p64, t64, q))
                f_ref = float(objective(m, kn64, p64, t64, jnp.asarray(q_ref)))
                r_ours = np.asarray(residuals(m, kn64, t64, q).pos[:2])
                r_ref = np.asarray(residuals(m, kn64, t64, jnp.asarray(q_ref)).pos[:2])
            assert f_ours <= 1.01 * f_ref
            assert np.all((r_ref > 1e-3) | (r_ours <= 1e-3))


# ----------------------------------------------------------------------------- robustness


def _iterates(kn, p, t, q0, n):
    def body(q, _):
        q = ik.step(kn, p, t, q)
        return q, q

    return jax.lax.scan(body, jnp.clip(q0, kn.q_lo, kn.q_hi), None, length=n)[1]


def test_limits_hold_every_iteration_and_unreachable_is_best_effort():
    """Targets 3 m away: every iterate inside the limits, finite, objective not above the start."""
    rng = np.random.default_rng(7)
    emb, frames, kn, p, t, q0, _ = _problem("franka_hand", rng)
    t = t._replace(pos=t.pos + np.array([3.0, -2.0, 1.0]))
    kn32, p32, t32 = (ik.cast(x, jnp.float32) for x in (kn, p, t))
    qs = np.asarray(jax.jit(_iterates, static_argnums=(4,))(kn32, p32, t32, jnp.asarray(q0, jnp.float32), 200))
    assert np.all(np.isfinite(qs))
    lo, hi = np.asarray(kn32.q_lo), np.asarray(kn32.q_hi)  # the limits as float32 holds them
    assert np.all(qs >= lo) and np.all(qs <= hi)
    f = jax.jit(ik.objective)
    f0 = float(f(emb.mjx_model, kn32, p32, t32, jnp.asarray(q0, jnp.float32)))
    f1 = float(f(emb.mjx_model, kn32, p32, t32, jnp.asarray(qs[-1])))
    assert f1 < f0
    res = jax.jit(ik.residuals)(emb.mjx_model, kn32, t32, jnp.asarray(qs[-1]))  # jitted: see test_converged_...
    assert np.all(np.isfinite(res.pos)) and float(res.pos.min()) > 2.0  # reports how far it is


def test_near_singular_configuration_stays_finite():
    """Franka stretched straight (joints 2, 4, 6 aligned: a singular arm), targets just beyond reach."""
    rng = np.random.default_rng(8)
    emb, frames, kn, p, t, q0, _ = _problem("franka_umi", rng)
    a = np.array([0.0, 0.0, 0.0, -0.0699, 0.0, 0.0, 0.0])  # joint4's upper limit is -0.0698
    q0 = np.asarray(emb.qpos(a, 0.5), np.float64)
    d = mujoco.MjData(emb.mj_model)
    d.qpos[:] = q0
    mujoco.mj_kinematics(emb.mj_model, d)
    tips = [emb.mj_model.site(s).id for s in emb.tip_sites]
    pos = t.pos.copy()
    pos[:2] = d.site_xpos[tips] + np.array([0.0, 0.0, 0.05])  # straight up, out of reach
    t = t._replace(pos=pos, q_posture=q0)
    kn32, p32, t32 = (ik.cast(x, jnp.float32) for x in (kn, p, t))
    qs = np.asarray(jax.jit(_iterates, static_argnums=(4,))(kn32, p32, t32, jnp.asarray(q0, jnp.float32), 50))
    assert np.all(np.isfinite(qs))
    assert np.all(qs >= np.asarray(kn32.q_lo)) and np.all(qs <= np.asarray(kn32.q_hi))


def test_solve_jits_once_and_batches():
    """float32 smoke: shapes, no NaN, vmapped over a batch, one trace for new targets."""
    rng = np.random.default_rng(9)
    emb, frames, kn, p, t, q0, _ = _problem("franka_hand", rng)
    traces = []

    @jax.jit
    def batch(t, q0):
        traces.append(1)
        return jax.vmap(lambda tt, qq: ik.solve(kn, p, tt, qq, n_iters=5))(t, q0)

    for shift in (0.0, 0.01):
        tb = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x, jnp.float32)] * 4), t._replace(pos=t.pos + shift))
        q = batch(tb, jnp.stack([jnp.asarray(q0, jnp.float32)] * 4))
        assert q.shape == (4, emb.nq) and q.dtype == jnp.float32
        assert np.all(np.isfinite(np.asarray(q)))
    assert len(traces) == 1


def test_kin_rejects_bad_names():
    m = robots.load("franka_umi").mj_model
    with pytest.raises(ValueError, match="no site named 'nope'"):
        ik.kin(m, [("site", "nope")])
    with pytest.raises(ValueError, match="'site' or 'body'"):
        ik.kin(m, [("geom", "x")])
