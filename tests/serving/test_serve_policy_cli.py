"""experiments/serve_policy.py's reading of a calibrated T_ee_cam (every accepted file form)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from cloak_jax import transforms as tf

_path = Path(__file__).resolve().parents[2] / "experiments" / "serve_policy.py"
_spec = importlib.util.spec_from_file_location("serve_policy", _path)
serve_policy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(serve_policy)


def test_T_ee_cam_reads_from_npy_txt_json_and_a_calibration_row(tmp_path):
    T = tf.make_T(tf.euler_xyz_to_matrix([-0.33, 0.006, -1.56]), [-0.075, 0.029, 0.023])
    np.save(tmp_path / "T.npy", T)
    np.savetxt(tmp_path / "T.txt", T)
    (tmp_path / "T.json").write_text(json.dumps(T.tolist()))
    (tmp_path / "Td.json").write_text(json.dumps({"T_ee_cam": T.tolist()}))
    row = {"episode_index": 3, "T_ee_cam_xyz": T[:3, 3].tolist(),
           "T_ee_cam_quat_wxyz": tf.matrix_to_quat_wxyz(T[:3, :3]).tolist()}
    (tmp_path / "row.jsonl").write_text(json.dumps(row) + "\n")
    for name in ("T.npy", "T.txt", "T.json", "Td.json", "row.jsonl"):
        np.testing.assert_allclose(serve_policy.read_pose(tmp_path / name), T, atol=1e-9, err_msg=name)
    (tmp_path / "two.jsonl").write_text(json.dumps(row) + "\n" + json.dumps(row) + "\n")
    with pytest.raises(ValueError, match="has 2 rows"):
        serve_policy.read_pose(tmp_path / "two.jsonl")
    np.save(tmp_path / "bad.npy", np.eye(3))
    with pytest.raises(ValueError, match="expected a 4 x 4"):
        serve_policy.read_pose(tmp_path / "bad.npy")


def test_T_src_trg_reads_its_own_key(tmp_path):
    T = tf.make_T(tf.euler_xyz_to_matrix([0.0, 0.0, 0.4]), [0.1, -0.2, 0.05])
    (tmp_path / "mount.json").write_text(json.dumps({"T_src_trg": T.tolist()}))
    np.testing.assert_allclose(serve_policy.read_pose(tmp_path / "mount.json", "T_src_trg"), T, atol=1e-12)
    with pytest.raises(ValueError, match="no 'T_ee_cam' entry"):
        serve_policy.read_pose(tmp_path / "mount.json")  # a T_src_trg file is not a T_ee_cam
