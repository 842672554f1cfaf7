"""The episode reader: shapes, action chunks clamped at the end, filters, split, T_ee_cam sources."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cloak_jax.data import Episodes, read_calibration_table, split_episodes

from .conftest import decode_frame, state_of, true_T_ee_cam, write_calibration, write_tiny


def test_sample_fields(tiny):
    eps = Episodes(tiny, val_fraction=0.0)
    s = eps.sample(1, 4)
    assert s["wrist"].shape == s["exterior"].shape == (36, 64, 3) and s["wrist"].dtype == np.uint8
    assert s["state"].shape == (8,) and s["state"].dtype == np.float32
    assert s["actions"].shape == (16, 8) and s["actions"].dtype == np.float32
    assert s["T_ee_cam"].shape == (4, 4)
    assert (s["episode_index"], s["frame_index"]) == (1, 4)
    assert decode_frame(s["wrist"]) == (1, 4) and decode_frame(s["exterior"]) == (1, 4)
    np.testing.assert_array_equal(s["state"], state_of(1, 12)[4])
    assert s["prompt"] == "task number 1"
    # the exterior choice picks a camera (tinted blue channel: 60 per camera index)
    assert abs(int(eps.sample(1, 4, exterior=1)["exterior"][..., 2].mean()) - 120) < 10


@pytest.mark.parametrize("t", [0, 5, 8])
def test_action_chunk_clamped_at_episode_end(tiny, t):
    eps = Episodes(tiny, val_fraction=0.0)
    n = 9  # episode 2
    action = state_of(2, n) + 0.5
    action[:, 7] = np.clip(state_of(2, n)[:, 7] + 0.05, 0, 1)
    # independent reference: pad the action sequence with its last row, then slice
    ref = np.concatenate([action, np.repeat(action[-1:], 16, axis=0)])[t:t + 16]
    np.testing.assert_allclose(eps.action_chunk(2, t), ref, rtol=0, atol=1e-6)
    assert (eps.action_chunk(2, t)[max(n - t, 1):] == action[-1]).all()


def test_success_filter(tmp_path):
    root = write_tiny(tmp_path / "ds", lengths=(5, 6, 7, 8), failed=(1, 3))
    eps = Episodes(root, val_fraction=0.0)
    assert list(eps.episodes("train")) == [0, 2]
    assert eps.report.failed == 2 and eps.report.skipped == {1: "failed", 3: "failed"}
    assert eps.num_frames("train") == 5 + 7
    with pytest.raises(KeyError, match="episode 1 is not kept \\(failed\\)"):
        eps.episode(1)


def test_calibration_table_outliers_and_poses(tiny, tmp_path):
    table = write_calibration(tmp_path / "calib.jsonl", {
        0: {}, 1: {"outlier": True}, 3: {"status": "too few open frames", "converged": False}})  # 2: no row
    eps = Episodes(tiny, calibration_table=table, val_fraction=0.0)
    assert list(eps.episodes("train")) == [0]
    r = eps.report
    assert (r.outlier, r.uncalibrated, r.failed, r.train) == (1, 2, 0, 1)
    # the pose comes from the table's xyz + wxyz quaternion, converted independently by scipy
    import json

    row = json.loads(table.read_text().splitlines()[0])
    ref = Rotation.from_quat(np.roll(row["T_ee_cam_quat_wxyz"], -1)).as_matrix()  # scipy wants xyzw
    np.testing.assert_allclose(eps.episode(0)["T_ee_cam"][:3, :3], ref, atol=1e-6)
    np.testing.assert_allclose(eps.episode(0)["T_ee_cam"][:3, 3], row["T_ee_cam_xyz"], atol=1e-7)
    np.testing.assert_allclose(eps.episode(0)["T_ee_cam"], true_T_ee_cam(0), atol=1e-6)


def test_calibration_table_bad_rows(tmp_path, tiny):
    bad = write_calibration(tmp_path / "bad.jsonl", {0: {"outlier": "no"}})
    with pytest.raises(ValueError, match="line 1: field 'outlier'"):
        Episodes(tiny, calibration_table=bad)
    path = tmp_path / "missing.jsonl"
    path.write_text('{"episode_index": 0}\n')
    with pytest.raises(ValueError, match="field 'T_ee_cam_xyz' is missing"):
        read_calibration_table(path)
    path.write_text("{not json\n")
    with pytest.raises(ValueError, match="missing.jsonl:1 is not valid JSON"):
        read_calibration_table(path)


def test_T_ee_cam_from_the_dataset_extrinsics(tiny):
    eps = Episodes(tiny, val_fraction=0.0)
    for e in range(4):
        np.testing.assert_allclose(eps.episode(e)["T_ee_cam"], true_T_ee_cam(e), atol=1e-5)


def test_nan_in_actions_skips_and_counts(tmp_path):
    root = write_tiny(tmp_path / "ds", lengths=(5, 6, 7), nan_action=(1,))
    eps = Episodes(root, val_fraction=0.0)
    assert list(eps.episodes("train")) == [0, 2]
    assert eps.report.nonfinite == 1 and eps.report.skipped == {1: "nonfinite"}
    assert "1 with NaN/inf" in eps.report.summary()


def test_split_deterministic_disjoint_and_sized():
    eps = np.arange(100, 140)
    train, val = split_episodes(eps, 0.05, seed=0)
    assert len(val) == 2 and len(train) == 38
    assert set(train) | set(val) == set(eps) and not set(train) & set(val)
    t2, v2 = split_episodes(eps[::-1].copy(), 0.05, seed=0)  # order of the input does not matter
    np.testing.assert_array_equal(v2, val)
    np.testing.assert_array_equal(t2, train)
    _, v3 = split_episodes(eps, 0.05, seed=1)
    assert not np.array_equal(v3, val)  # another seed, another split (fixed hash values)
    # an episode's side does not depend on unrelated episodes beyond the count: growing the
    # dataset 20x keeps about the same validation share
    _, vbig = split_episodes(np.arange(2000), 0.05, seed=0)
    assert len(vbig) == 100
    assert split_episodes([3], 0.05)[1].size == 0 and split_episodes([3, 4], 0.05)[1].size == 1
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(eps, 1.5)


def test_reader_split_matches_split_function(tmp_path):
    root = write_tiny(tmp_path / "ds", lengths=(4,) * 24, failed=(5,))
    eps = Episodes(root, val_fraction=0.1, split_seed=7)
    kept = [e for e in range(24) if e != 5]
    train, val = split_episodes(kept, 0.1, seed=7)
    np.testing.assert_array_equal(eps.episodes("val"), val)
    np.testing.assert_array_equal(eps.episodes("train"), train)
    assert len(val) == 3 and eps.report.val_frames == 12
    again = Episodes(root, val_fraction=0.1, split_seed=7)
    np.testing.assert_array_equal(again.episodes("val"), val)


def test_missing_columns_need_a_table(tmp_path):
    from cloak_jax.data import Layout

    root = write_tiny(tmp_path / "ds", lengths=(3,))
    with pytest.raises(ValueError, match="pass calibration_table="):
        Episodes(root, layout=Layout(wrist_extrinsics="no_such_column"))
    with pytest.raises(ValueError, match="feature 'obs' is not in meta/info.json"):
        Episodes(root, layout=Layout(state="obs"))
