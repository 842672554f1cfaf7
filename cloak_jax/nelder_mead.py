"""Nelder–Mead in JAX: a jitted, fixed-shape, batch-native derivative-free minimiser.

The core runs a *batch* of independent problems in lock-step, ``f: [B, n] -> [B]``, under one
`lax.while_loop`; `nelder_mead` is the single-problem form (also usable under `vmap`). Batch-
native matters for speed: each iteration costs exactly two batched evaluations of f (the
reflection, then one of expansion / outside / inside contraction per problem), and the shrink
step (n evaluations) runs under a `lax.cond` only when some problem needs it — under a plain
`vmap` of a single-problem loop every branch would be evaluated every iteration.

Coefficients are the standard ones (Nelder & Mead 1965; scipy's defaults): reflection
alpha = 1, expansion gamma = 2, contraction rho = 0.5, shrink sigma = 0.5. The initial simplex is
x0 plus `step[i]` along each axis i. `adaptive=True` uses the dimension-dependent coefficients
of Gao & Han (2012) — alpha = 1, gamma = 1 + 2/n, rho = 0.75 - 1/(2n), sigma = 1 - 1/n — which
stall less in n >= 4 dimensions (scipy's `adaptive` option). A problem stops (its simplex frozen, no more counted
evaluations) once both hold, as in scipy:
  max_i |x_i - x_best|_inf <= xatol  and  max_i |f_i - f_best| <= fatol;
each stops after `max_iter` iterations of its own. Shapes: ``B`` problems, ``n`` dimensions.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

ALPHA, GAMMA, RHO, SIGMA = 1.0, 2.0, 0.5, 0.5


def coefficients(n: int, adaptive: bool) -> tuple[float, float, float, float]:
    """(alpha, gamma, rho, sigma): standard, or Gao & Han's adaptive ones for dimension n."""
    if not adaptive:
        return ALPHA, GAMMA, RHO, SIGMA
    return 1.0, 1.0 + 2.0 / n, 0.75 - 1.0 / (2.0 * n), 1.0 - 1.0 / n


class NMResult(NamedTuple):
    x: Float[Array, "*b n"]  # best point
    fun: Float[Array, "*b"]  # f at x
    n_iter: Int[Array, "*b"]  # steps this problem took before it converged (or max_iter); waits excluded
    n_evals: Int[Array, "*b"]  # evaluations of f counted for this problem
    converged: Bool[Array, "*b"]  # tolerances met before max_iter


def _sort(xs, fs):
    order = jnp.argsort(fs, axis=-1)
    return jnp.take_along_axis(xs, order[..., None], axis=1), jnp.take_along_axis(fs, order, axis=1)


def nelder_mead_batch(
    f: Callable[[Float[Array, "B n"]], Float[Array, " B"]],
    x0: Float[Array, "B n"],
    step: Float[Array, "n"] | float = 0.1,
    max_iter: int = 200,
    xatol: float = 1e-4,
    fatol: float = 1e-6,
    adaptive: bool = False,
    f_at: Callable[[Float[Array, "M n"], Int[Array, " M"]], Float[Array, " M"]] | None = None,
    shrink_capacity: float = 1.0,
) -> NMResult:
    """Minimise B independent problems at once; `f` maps [B, n] points to [B] values (pure).

    Shrink compaction (for large batches): the lock-step batch evaluates a shrink for every
    problem whenever any problem shrinks, which in a batch of thousands is nearly every
    iteration (n extra evaluations of the whole batch). Given `f_at(x [M, n], idx [M]) -> [M]`
    (problem idx[m] evaluated at x[m]) and `shrink_capacity` < 1, an iteration shrinks at most
    ceil(shrink_capacity * B) problems, evaluating only theirs (those that have waited longest
    first, then by index); a problem beyond the capacity keeps its simplex and waits: it repeats
    the same (deterministic) step next iteration and shrinks then. A wait is not one of the
    problem's `max_iter` iterations (`n_iter` counts the steps it took), so each problem takes
    the same steps and reaches the same result whatever the capacity, its batch or its position
    in it; the loop runs until every problem has converged or taken `max_iter` steps. Its
    `n_evals` does count the waits' repeated evaluations (they are computed).
    """
    x0 = jnp.asarray(x0)
    B, n = x0.shape
    if not 0.0 < shrink_capacity <= 1.0:
        raise ValueError(f"shrink_capacity must be in (0, 1], got {shrink_capacity}")
    cap = B if (f_at is None or shrink_capacity >= 1.0) else max(1, int(-(-shrink_capacity * B // 1)))
    alpha, gamma, rho, sigma = coefficients(n, adaptive)
    step = jnp.broadcast_to(jnp.asarray(step, x0.dtype), (n,))
    simplex = jnp.concatenate([x0[:, None, :], x0[:, None, :] + jnp.diag(step)[None]], axis=1)  # B n+1 n
    fs = jax.vmap(f, in_axes=1, out_axes=1)(simplex)  # B n+1
    xs, fs = _sort(simplex, fs)

    def done_of(xs, fs):
        xspread = jnp.max(jnp.abs(xs[:, 1:] - xs[:, :1]), axis=(1, 2))
        fspread = jnp.max(jnp.abs(fs[:, 1:] - fs[:, :1]), axis=1)
        return (xspread <= xatol) & (fspread <= fatol)

    init = dict(
        xs=xs, fs=fs, it=jnp.int32(0), wait=jnp.zeros(B, jnp.int32),
        n_iter=jnp.zeros(B, jnp.int32), n_evals=jnp.full(B, n + 1, jnp.int32), done=done_of(xs, fs),
    )
    # A shrinking problem waits at most ceil((B - 1) / cap) iterations (longest wait served
    # first), so this bound on the lock-step loop never cuts a problem's own max_iter steps short.
    loop_bound = max_iter * (1 + -(-(B - 1) // cap)) if cap < B else max_iter

    def running(s):
        return ~s["done"] & (s["n_iter"] < max_iter)

    def cond(s):
        return (s["it"] < loop_bound) & jnp.any(running(s))

    def body(s):
        xs, fs, active = s["xs"], s["fs"], running(s)
        best, worst = xs[:, 0], xs[:, -1]
        f_best, f_second, f_worst = fs[:, 0], fs[:, -2], fs[:, -1]
        c = jnp.mean(xs[:, :-1], axis=1)
        xr = c + alpha * (c - worst)
        fr = f(xr)
        # Second point per problem: expansion if the reflection beat the best, else a contraction
        # (outside if it beat the worst, inside otherwise). Accepting xr needs no second point.
        expand = fr < f_best
        accept_r = (fr >= f_best) & (fr < f_second)
        outside = (fr >= f_second) & (fr < f_worst)
        x2 = jnp.where(
            expand[:, None], c + gamma * (xr - c),
            jnp.where(outside[:, None], c + rho * (xr - c), c + rho * (worst - c)),
        )
        f2 = f(x2)
        take2 = (expand & (f2 < fr)) | (outside & (f2 <= fr)) | (~expand & ~accept_r & ~outside & (f2 < f_worst))
        take_r = (expand & ~(f2 < fr)) | accept_r
        shrink = active & ~take2 & ~take_r
        new_x = jnp.where(take2[:, None], x2, xr)
        new_f = jnp.where(take2, f2, fr)
        replace = active & (take2 | take_r)
        xs = xs.at[:, -1].set(jnp.where(replace[:, None], new_x, worst))
        fs = fs.at[:, -1].set(jnp.where(replace, new_f, f_worst))

        def do_shrink(xf):
            xs, fs = xf
            shrunk = best[:, None] + sigma * (xs[:, 1:] - best[:, None])
            f_shrunk = jax.vmap(f, in_axes=1, out_axes=1)(shrunk)
            xs = jnp.where(shrink[:, None, None], xs.at[:, 1:].set(shrunk), xs)
            fs = jnp.where(shrink[:, None], fs.at[:, 1:].set(f_shrunk), fs)
            return xs, fs

        def do_shrink_compact(xf):
            xs, fs = xf
            served = shrink[pid]  # [cap]
            pts = best[pid][:, None] + sigma * (xs[pid, 1:] - best[pid][:, None])  # cap n n
            f_pts = f_at(pts.reshape(cap * n, n), jnp.repeat(pid, n)).reshape(cap, n)
            xs_p = jnp.where(served[:, None, None], xs[pid].at[:, 1:].set(pts), xs[pid])
            fs_p = jnp.where(served[:, None], fs[pid].at[:, 1:].set(f_pts), fs[pid])
            return xs.at[pid].set(xs_p), fs.at[pid].set(fs_p)

        if cap < B:
            # Shrinking problems first, the longest-waiting of them first, then by index.
            pid = jnp.argsort(jnp.where(shrink, -s["wait"], 1), stable=True)[:cap]
            wanted = shrink
            shrink = jnp.zeros(B, bool).at[pid].set(shrink[pid])  # served (and counted) this iteration
            waiting = wanted & ~shrink
            xs, fs = jax.lax.cond(jnp.any(shrink), do_shrink_compact, lambda xf: xf, (xs, fs))
        else:
            waiting = jnp.zeros(B, bool)
            xs, fs = jax.lax.cond(jnp.any(shrink), do_shrink, lambda xf: xf, (xs, fs))
        xs, fs = _sort(xs, fs)
        n_evals = s["n_evals"] + jnp.where(active, 2 + n * shrink, 0)
        return dict(
            xs=xs, fs=fs, it=s["it"] + 1, wait=jnp.where(waiting, s["wait"] + 1, 0),
            n_iter=s["n_iter"] + (active & ~waiting).astype(jnp.int32), n_evals=n_evals,
            done=s["done"] | done_of(xs, fs),
        )

    s = jax.lax.while_loop(cond, body, init)
    return NMResult(x=s["xs"][:, 0], fun=s["fs"][:, 0], n_iter=s["n_iter"], n_evals=s["n_evals"], converged=s["done"])


def nelder_mead(
    f: Callable[[Float[Array, " n"]], Float[Array, ""]],
    x0: Float[Array, " n"],
    step: Float[Array, "n"] | float = 0.1,
    max_iter: int = 200,
    xatol: float = 1e-4,
    fatol: float = 1e-6,
    adaptive: bool = False,
) -> NMResult:
    """Minimise one problem f: [n] -> scalar from x0 (jittable; vmap-able, see module doc)."""
    res = nelder_mead_batch(jax.vmap(f), jnp.asarray(x0)[None], step, max_iter, xatol, fatol, adaptive)
    return jax.tree.map(lambda a: a[0], res)
