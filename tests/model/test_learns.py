"""The debug model overfits a fixed fake batch, and sampling then reproduces its actions."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from cloak_jax.model import get_config

STEPS = 200  # issue budget: <= 300
NUM_NOISE = 8  # (noise, t) draws per example, sharing one prefix pass
# The suite compiles at XLA CPU -O0 (tests/conftest.py): cheap compiles, slower code. This test
# runs its train step 200 times, so that one program is compiled at XLA's default level instead
# (a per-function override of the process-wide flag; the same operations, faster code).
STEP_COMPILER_OPTIONS = {"xla_backend_optimization_level": 2}


def test_debug_overfits_fixed_batch():
    cfg = get_config("debug")
    batch = cfg.fake_batch(2, seed=0)
    graphdef, params = nnx.split(cfg.create(jax.random.key(0)))
    tx = optax.chain(
        optax.clip_by_global_norm(1.0),
        optax.adam(optax.warmup_cosine_decay_schedule(0.0, 5e-3, 10, STEPS, 0.0), b2=0.95),
    )
    eval_keys = jax.random.split(jax.random.key(99), 16)

    @jax.jit
    def eval_loss(p):  # fixed (noise, t) draws: a deterministic before/after comparison
        return jnp.mean(jax.vmap(lambda k: nnx.merge(graphdef, p).compute_loss(k, batch))(eval_keys))

    @functools.partial(jax.jit, compiler_options=STEP_COMPILER_OPTIONS)
    def step(p, opt_state, rng):
        loss, grads = jax.value_and_grad(lambda p: nnx.merge(graphdef, p).compute_loss(rng, batch, NUM_NOISE))(p)
        updates, opt_state = tx.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, loss

    opt_state = tx.init(params)
    before = float(eval_loss(params))
    for i in range(STEPS):
        params, opt_state, loss = step(params, opt_state, jax.random.fold_in(jax.random.key(1), i))
        assert np.isfinite(loss), i
    after = float(eval_loss(params))
    print(f"debug overfit: eval loss {before:.4f} -> {after:.4f} ({before / after:.1f}x) in {STEPS} steps")
    assert before / after >= 10.0, (before, after)

    actions = jax.jit(lambda p, r, o: nnx.merge(graphdef, p).sample_actions(r, o))(
        params, jax.random.key(5), batch.observation
    )
    mse, var = float(jnp.mean((actions - batch.actions) ** 2)), float(jnp.var(batch.actions))
    print(f"debug overfit: sampled-action MSE {mse:.4f} vs action variance {var:.4f}")
    assert mse < 0.2 * var, (mse, var)
