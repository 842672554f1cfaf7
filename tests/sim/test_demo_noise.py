"""Execution noise in the source demonstrations: the arm is perturbed, the recorded action is the expert's."""

from __future__ import annotations

import numpy as np

from cloak_jax.data import Layout, sim_demos


def test_noisy_demo_executes_noise_but_records_the_clean_expert():
    lay = Layout()
    clean = sim_demos.make_episode("remove", seed=0, index=1, noise_prob=0.0, slip_prob=0.0)
    noisy = sim_demos.make_episode("remove", seed=0, index=1, noise_prob=1.0, noise_rad=0.02, slip_prob=0.0)
    assert clean["noise_rad"] == 0.0 and noisy["noise_rad"] == 0.02
    s_c, a_c = clean["columns"][lay.state], clean["columns"][lay.action]
    s_n, a_n = noisy["columns"][lay.state], noisy["columns"][lay.action]
    # the same start and the same open-loop plan: the first chunk's recorded targets agree
    np.testing.assert_array_equal(s_c[0], s_n[0])
    np.testing.assert_allclose(a_n[:8], a_c[:8], atol=1e-9)
    # without noise the next state is the recorded target; with noise it is off by ~noise_rad per joint
    np.testing.assert_allclose(s_c[1:, :7], a_c[:-1, :7], atol=1e-5)
    dev = s_n[1:, :7] - a_n[:-1, :7]
    assert 0.012 < dev.std() < 0.03 and abs(dev.mean()) < 0.005
    assert noisy["success"]  # the expert's plan survives noise of this size


def test_a_gripper_slip_closes_on_nothing_and_records_the_expert_open():
    lay = Layout()
    ep = sim_demos.make_episode("move", seed=0, index=1, noise_prob=1.0, slip_prob=1.0)
    ref = sim_demos.make_episode("move", seed=0, index=1, noise_prob=1.0, slip_prob=0.0)
    assert ref["slip"] is None and ep["noise_rad"] == ref["noise_rad"] > 0
    start, end = ep["slip"]
    lo, hi = sim_demos.SLIP_STEPS
    assert sim_demos.SLIP_START <= start and lo <= end - start <= hi
    s, a = ep["columns"][lay.state], ep["columns"][lay.action]
    # executed: the fingers shut fully (nothing between them to stall on), then reopen after the window
    assert s[end, 7] > 0.99 and np.all(s[end + 5 : end + 8, 7] < 1e-6)
    # recorded: the expert's open command throughout; the arm (noise included: its own random
    # stream) executes and records exactly what the episode without a slip does
    np.testing.assert_array_equal(a[: end + 1, 7], 0.0)
    n = min(len(s), len(ref["columns"][lay.state]))
    np.testing.assert_allclose(s[:n, :7], ref["columns"][lay.state][:n, :7], atol=1e-9)
    np.testing.assert_allclose(a[:n, :7], ref["columns"][lay.action][:n, :7], atol=1e-9)
    # the slip ends far enough before the expert's own close, and the task still succeeds
    assert np.flatnonzero(a[:, 7] > 0.5)[0] >= end + sim_demos.SLIP_CLEARANCE and ep["success"]
