"""Closed-loop episodes: the still policy reaches no stage; the same trial, policy and seed give the
same stages and frames; environments in lockstep equal one by one (the oracle on every
embodiment: test_oracle.py)."""

from __future__ import annotations

import numpy as np
import pytest

from cloak_jax import robots
from cloak_jax.sim import policies, trials
from cloak_jax.sim.env import SimEnv
from cloak_jax.sim.rollout import run_episode


@pytest.mark.parametrize("task", ["pick_place", "remove", "move", "fold"])
def test_still_reaches_nothing(task):
    emb = robots.load(robots.SOURCE)
    tr = [t for t in trials.standard("test") if t["task"] == task][0]
    env = SimEnv(emb, tr, render=False)
    try:
        rec = run_episode(env, policies.Still(), max_steps=120)
    finally:
        env.close()
    assert rec["highest"] == 0 and rec["steps"] == 120 and rec["queries"] == 15


def test_deterministic():
    emb = robots.load(robots.SOURCE)
    tr = [t for t in trials.standard("test") if t["task"] == "move"][0]
    recs = []
    for _ in range(2):
        env = SimEnv(emb, tr)
        try:
            recs.append(run_episode(env, policies.Oracle(emb), max_steps=48, keyframes=True))
        finally:
            env.close()
    a, b = recs
    assert a["stages"] == b["stages"] and a["highest"] >= 1
    assert len(a["frames"]) == len(b["frames"]) == 7
    for (ta, wa, ea), (tb, wb, eb) in zip(a["frames"], b["frames"]):
        assert ta == tb and np.array_equal(wa, wb) and np.array_equal(ea, eb)
    assert a["frames"][0][1].shape == (180, 320, 3) and a["frames"][-1][1].std() > 10


def test_batch_in_lockstep_equals_one_by_one():
    from cloak_jax.sim.rollout import Batch, run_batch

    emb = robots.load(robots.SOURCE)
    ts = [t for t in trials.standard("test") if t["index"] == 1][:3]
    envs = [SimEnv(emb, t, render=False) for t in ts]
    try:
        batch = run_batch(envs, Batch([policies.Oracle(emb) for _ in envs]), max_steps=40)
        single = [run_episode(e, policies.Oracle(emb), max_steps=40) for e in envs]
    finally:
        for e in envs:
            e.close()
    for b, s in zip(batch, single):
        assert b["stages"] == s["stages"] and b["steps"] == s["steps"] and b["queries"] == s["queries"]
    for r in batch + single:  # the policy's share of the wall time, the first (compiling) call within it
        assert 0 < r["first_query_s"] <= r["policy_s"] <= r["wall_s"]
    # every env of the batch sat in the same first call; the longest-running one in every call
    assert len({r["first_query_s"] for r in batch}) == 1
    assert max(r["policy_s"] for r in batch) == batch[np.argmax([r["queries"] for r in batch])]["policy_s"]
