"""Source demonstrations recorded in the simulator (cloak_jax.data.sim_demos): what the training data holds."""

from __future__ import annotations

import numpy as np

from cloak_jax import robots
from cloak_jax.data import Layout
from cloak_jax.data import sim_demos


def test_demo_episode_records_the_executed_expert():
    ep = sim_demos.make_episode("remove", seed=0, index=0)
    lay = Layout()
    state, action = ep["columns"][lay.state], ep["columns"][lay.action]
    n = len(state)
    assert ep["success"] and ep["record"]["steps"] == n and 30 < n < 200
    assert state.shape == action.shape == (n, 8)
    src = robots.load(robots.SOURCE)
    lo, hi = src.arm_range[:, 0], src.arm_range[:, 1]
    assert ((action[:, :7] >= lo - 1e-6) & (action[:, :7] <= hi + 1e-6)).all()
    # kinematic tracking: the next state is the action (arm), within the velocity limit of 2 rad/s
    np.testing.assert_allclose(state[1:, :7], action[:-1, :7], atol=1e-5)
    assert np.abs(np.diff(state[:, :7], axis=0)).max() <= 2.0 / 15 + 1e-6
    assert state[0, 7] == 0 and state[:, 7].max() > 0.3  # opens, closes on the object
    # the expert commands fully closed (DROID's binarized gripper); the fingers stall on the object
    from cloak_jax.sim.expert import CLOSED

    assert action[0, 7] == 0 and action[:, 7].max() == CLOSED and action[-1, 7] < 0.5  # opening at the end
    assert state[:, 7].max() < CLOSED - 0.05
    w = ep["videos"][lay.wrist]
    assert w.shape == (n, 180, 320, 3) and w.dtype == np.uint8 and w.std() > 10
    assert ep["task"].startswith(("Remove", "Take"))


def test_episode_trials_inverts_generate_and_refuses_other_datasets(tmp_path):
    import json

    import pytest

    from cloak_jax.sim import trials

    root = sim_demos.generate(tmp_path / "d", 1, seed=3, tasks=["move", "remove"], progress=False)
    got = sim_demos.episode_trials(root, [1, 0])
    assert got == [trials.make_trial("remove", trials.DATA_SEED_BASE + 3, 0),
                   trials.make_trial("move", trials.DATA_SEED_BASE + 3, 0)]
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["sim"]["seed"] = 4  # another seed's trials: the recorded prompts no longer match
    info_path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="is not its trial's"):
        sim_demos.episode_trials(root, [0])
    del info["sim"]
    info_path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="not a make_dataset.py --sim dataset"):
        sim_demos.episode_trials(root, [0])
