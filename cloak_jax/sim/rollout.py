"""The episode loop: 15 Hz, at most 900 steps, a chunk executed for `open_loop_horizon` steps per query, early stop at success.

`run_episode(env, policy)` resets both, then repeats: observe (the two camera images, unless the
policy says `needs_images = False`), `policy.infer(obs)`, execute the first `horizon` actions of
`out.actions` ([H, nq] target qpos) one 15 Hz step each, updating the stage tracker after every
step; it stops at the final stage or after `max_steps`. With `keyframes=True` it keeps the two
images of every query (for a filmstrip; `run_batch` takes one flag per environment too).
Deterministic: the same trial, policy and seed give the same stages and frames (MuJoCo is
deterministic on one thread; nothing here draws randomness).

`run_batch(envs, policy)` runs several trials in lockstep against one *batched* policy, so one
model call serves every environment still running: the policy offers `reset_batch(n)` (start n
episodes) and `infer_batch(obs, which) -> [out, ...]`: `obs` one observation per environment
still running (the keys of `infer`'s), `which` their indices in `envs` (a policy keeps per-episode
state, e.g. retargeting warm starts, by index). A finished environment is left out of the call
(it takes no further steps). `cloak_jax.policy.Policy` offers both (one batched model call);
`Batch([p0, p1, ...])` makes such a policy out of independent per-environment policies (the
reference policies). `run_episode` is `run_batch` of one.
"""

from __future__ import annotations

import time

import numpy as np

from cloak_jax.sim.env import MAX_STEPS, SimEnv
from cloak_jax.sim.tasks import STAGE_NAMES, StageTracker

OPEN_LOOP_HORIZON = 8  # openpi's DROID client


class Batch:
    """The batched protocol over independent policies, one per environment."""

    def __init__(self, policies: list):
        self.policies = list(policies)
        self.needs_images = any(getattr(p, "needs_images", True) for p in self.policies)

    def reset_batch(self, n: int) -> None:
        if n > len(self.policies):
            raise ValueError(f"Batch of {len(self.policies)} policies cannot run {n} environments")
        for p in self.policies[:n]:
            p.reset()

    def infer_batch(self, obs: list[dict], which: list[int]) -> list:
        return [self.policies[i].infer(o) for i, o in zip(which, obs)]


def run_batch(envs: list[SimEnv], policy, horizon: int = OPEN_LOOP_HORIZON, max_steps: int = MAX_STEPS,
              keyframes: bool | list[bool] = False, on_step=None) -> list[dict]:
    """Trials in lockstep (module docstring); one result record per env, in order (stages with
    their first step, success, steps, queries, wall time; policy_s: the wall time of the batched
    policy calls it took part in, first_query_s: the batch's first call, compiles included;
    "frames": [(step, wrist, exterior)] for the envs with keyframes: one flag for all or one per
    env). on_step(env, action): called before every step with the target qpos about to be executed
    (e.g. to record a demonstration)."""
    if horizon < 1:
        raise ValueError(f"open_loop_horizon must be >= 1, got {horizon}")
    film = [bool(keyframes)] * len(envs) if isinstance(keyframes, bool) else [bool(k) for k in keyframes]
    if len(film) != len(envs):
        raise ValueError(f"run_batch: {len(film)} keyframes flags for {len(envs)} environments")
    t0 = time.perf_counter()
    for env in envs:
        env.reset()
    policy.reset_batch(len(envs))
    trackers = [StageTracker(env.trial) for env in envs]
    for env, tk in zip(envs, trackers):
        tk.update(0, env.snapshot())
    frames = [[] for _ in envs]
    queries = [0] * len(envs)
    walls = [0.0] * len(envs)
    policy_s = [0.0] * len(envs)  # wall time of the policy calls each env took part in
    first_s = None  # the first call's wall time (it compiles the policy's pieces)
    images = getattr(policy, "needs_images", True)
    running = [i for i in range(len(envs))]
    while running:
        obs = [envs[i].observe(images=images or film[i]) for i in running]
        for i, o in zip(running, obs):
            if film[i]:
                frames[i].append((envs[i].t, o["wrist"], o["exterior"]))
        tq = time.perf_counter()
        outs = policy.infer_batch(obs, list(running))
        dq = time.perf_counter() - tq
        first_s = dq if first_s is None else first_s
        for i in running:
            policy_s[i] += dq
        if len(outs) != len(running):
            raise ValueError(f"infer_batch returned {len(outs)} outputs for {len(running)} observations")
        for i, out in zip(running, outs):
            env, tk = envs[i], trackers[i]
            actions = np.asarray(out.actions, np.float64)
            if actions.ndim != 2 or actions.shape[1] != env.emb.nq:
                raise ValueError(f"policy returned actions of shape {actions.shape}; expected [H, {env.emb.nq}] "
                                 f"target qpos of {env.emb.name}")
            queries[i] += 1
            for a in actions[:horizon]:
                if on_step is not None:
                    on_step(env, a)
                tk.update(env.t + 1, env.step(a))
                if tk.success or env.t >= max_steps:
                    break
        for i in list(running):
            if trackers[i].success or envs[i].t >= max_steps:
                running.remove(i)
                walls[i] = time.perf_counter() - t0
    recs = []
    for i, (env, tk) in enumerate(zip(envs, trackers)):
        trial = env.trial
        rec = {"trial": trial["id"], "task": trial["task"], "embodiment": env.emb.name, "prompt": trial["prompt"],
               "stages": [{"name": n, "step": s} for n, s in zip(STAGE_NAMES[trial["task"]], tk.reached)],
               "highest": tk.highest, "n_stages": tk.n, "progression": tk.progression, "success": tk.success,
               "steps": env.t, "queries": queries[i], "wall_s": round(walls[i], 3),
               "policy_s": round(policy_s[i], 3), "first_query_s": round(first_s, 3)}
        if film[i]:
            o = env.observe(images=True)
            rec["frames"] = frames[i] + [(env.t, o["wrist"], o["exterior"])]
        recs.append(rec)
    return recs


def run_episode(env: SimEnv, policy, horizon: int = OPEN_LOOP_HORIZON, max_steps: int = MAX_STEPS,
                keyframes: bool = False, on_step=None) -> dict:
    """One trial with a `Policy`-like policy (`reset()`, `infer(obs)`); `run_batch` of one."""
    return run_batch([env], Batch([policy]), horizon, max_steps, keyframes, on_step)[0]


__all__ = ["Batch", "OPEN_LOOP_HORIZON", "run_batch", "run_episode"]
