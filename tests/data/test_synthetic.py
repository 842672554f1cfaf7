"""The synthetic source-embodiment dataset: the expert's motion, stored truth, read back by the reader."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cloak_jax import robots
from cloak_jax.data import DataConfig, Episodes, Layout, make_loader
from cloak_jax.data import synthetic


@pytest.fixture(scope="module")
def episode():
    emb = robots.load(robots.SOURCE)
    return emb, synthetic.make_episode(emb, np.random.default_rng(11), speed=0.4, fail_prob=0.0)


def test_expert_grasps_where_it_aims(episode):
    emb, ep = episode
    lay = Layout()
    state, action = ep["columns"][lay.state], ep["columns"][lay.action]
    n = len(state)
    assert state.shape == action.shape == (n, 8) and ep["success"]
    np.testing.assert_array_equal(action[:-1], state[1:])  # joint-position targets of the next frame
    g = state[:, 7]
    t = ep["t_grasp"]
    assert g[t] == 0.0 and g[t + 6] > 0.2 and g[-1] == 0.0  # open at the object, closes, released at the end
    # independent check with MuJoCo's own kinematics on the embodiment's model: the tip midpoint
    # is at the grasp target when the gripper starts closing
    m = emb.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(emb.qpos(state[t, :7].astype(np.float64), 0.0))
    mujoco.mj_kinematics(m, d)
    mid = 0.5 * (d.site(emb.tip_sites[0]).xpos + d.site(emb.tip_sites[1]).xpos)
    assert np.linalg.norm(mid - ep["grasp_target"]) < 3e-3
    lo, hi = emb.arm_range[:, 0], emb.arm_range[:, 1]
    assert ((state[:, :7] >= lo - 1e-9) & (state[:, :7] <= hi + 1e-9)).all()


def test_images_and_camera_truth(episode):
    emb, ep = episode
    lay = Layout()
    wrist, ext = ep["videos"][lay.wrist], ep["videos"][lay.exterior[0]]
    assert wrist.shape[1:] == ext.shape[1:] == (180, 320, 3) and wrist.dtype == np.uint8
    assert wrist.std() > 10 and ext.std() > 10  # rendered scenes, not blank frames
    assert not np.array_equal(ext[0], ext[-1])  # the arm moves in the exterior view
    T, T0 = ep["T_ee_cam"], emb.wrist_camera.T_ee_cam
    assert 0 < np.linalg.norm(T[:3, 3] - T0[:3, 3]) <= 0.005 + 1e-9  # perturbed nominal, within bounds
    cos = (np.trace(T[:3, :3].T @ T0[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) <= 2.0 + 1e-6


def test_generated_dataset_reads_back(synthetic_root):
    eps = Episodes(synthetic_root, val_fraction=0.3)
    assert eps.report.total == 3 and eps.report.failed == 0 and eps.report.train == 2 and eps.report.val == 1
    s = eps.sample(int(eps.episodes("train")[0]), 5)
    assert s["wrist"].shape == (180, 320, 3) and s["exterior"].shape == (180, 320, 3)
    assert s["prompt"].split()[0] in ("Place", "Put", "Move")
    assert (synthetic_root / "meta" / "norm_stats.json").is_file()
    b = next(iter(make_loader(DataConfig(root=str(synthetic_root), batch_size=2, max_token_len=160))))
    assert b["wrist"].shape == (2, 224, 224, 3) and (b["wrist"][:, :49] == 0).all()
    assert np.abs(b["state"]).max() < 1.5  # quantile-normalized


def test_fixture_refuses_a_different_dataset(synthetic_root):
    with pytest.raises(FileExistsError, match="different dataset than the fixture"):
        synthetic.fixture(synthetic_root)
