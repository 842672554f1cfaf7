"""Silhouette Calibration: pseudo-GT on constructed scenes, pose recovery, sharding, bad input.

Small images (45 x 80) keep every solve a few seconds on CPU; the accuracy figures at DROID's
180 x 320 on >= 50 episodes are in docs/benchmarks.md (experiments/calibrate.py --synthetic).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from cloak_jax import robots
from cloak_jax.calibration import (CalibrationOptions, CalibrationResult, Crop, calibrate_episode,
                                   calibrate_episodes, flag_outliers, pose_errors, pseudo_gt_mask,
                                   write_table)
from cloak_jax.calibration.synthetic import perturb
from cloak_jax.raster import mask_renderer

H, W = 45, 80
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def emb():
    return robots.load("franka_robotiq")


def _mask(emb, T, K):
    q = jnp.asarray(emb.qpos(emb.arm_home(), 0.0), jnp.float32)
    return np.asarray(mask_renderer(emb).render(q, jnp.asarray(T, jnp.float32), jnp.asarray(K, jnp.float32), H, W))


# ----------------------------------------------------------------------------- pseudo-GT


def _three_region_scene(rng, n=40, h=30, w=60):
    """Columns: [0, 20) gripper (dark, rigid), [20, 40) dark moving background,
    [40, 60) bright rigid table. Each score alone is fooled by one of the distractors."""
    f = np.zeros((n, h, w, 3), np.float32)
    f[:, :, :20] = 20 + rng.normal(0, 1.0, (n, h, 20, 1))
    f[:, :, 20:40] = rng.uniform(0, 70, (n, h, 20, 1))  # dark on average, changes every frame
    f[:, :, 40:] = 200 + rng.normal(0, 3.0, (n, h, 20, 1))
    truth = np.zeros((h, w), bool)
    truth[:, :20] = True
    return np.clip(f, 0, 255).astype(np.uint8), truth


def test_pseudo_gt_rejects_dark_background_and_rigid_table():
    frames, truth = _three_region_scene(np.random.default_rng(0))
    n, h, w, _ = frames.shape
    crop = Crop(0, h, 0, w)
    m, cnt = pseudo_gt_mask(jnp.asarray(frames), jnp.zeros(n), jnp.ones(n, bool), crop)
    m = np.asarray(m)
    assert int(cnt) == n
    iou = (m & truth).sum() / (m | truth).sum()
    assert iou > 0.95, iou
    assert not m[:, 20:40].any(), "dark but moving background leaked into the mask"
    assert not m[:, 40:].any(), "rigid but bright table leaked into the mask"
    # the test has teeth: each score alone keeps one of the distractors
    gray = frames.astype(np.float32) @ np.array([0.299, 0.587, 0.114])
    med, std = np.median(gray, 0), gray.std(0)
    assert (med < np.median(med))[:, 20:40].mean() > 0.2
    assert (std < np.median(std))[:, 40:].mean() > 0.2


def test_pseudo_gt_ignores_padding_and_closed_frames():
    rng = np.random.default_rng(1)
    frames, truth = _three_region_scene(rng, n=30)
    crop = Crop(0, 30, 0, 60)
    ref, _ = pseudo_gt_mask(jnp.asarray(frames), jnp.zeros(30), jnp.ones(30, bool), crop)
    # 10 padded frames of garbage and 10 closed frames (gripper looks different) change nothing
    junk = rng.integers(0, 255, (20,) + frames.shape[1:], dtype=np.uint8)
    f2 = np.concatenate([frames, junk])
    g2 = np.r_[np.zeros(30), np.ones(10), np.zeros(10)].astype(np.float32)
    valid = np.r_[np.ones(40), np.zeros(10)].astype(bool)
    out, cnt = pseudo_gt_mask(jnp.asarray(f2), jnp.asarray(g2), jnp.asarray(valid), crop)
    assert int(cnt) == 30
    np.testing.assert_array_equal(np.asarray(out), np.asarray(ref))


def test_pseudo_gt_is_false_outside_the_crop():
    frames, _ = _three_region_scene(np.random.default_rng(2))
    crop = Crop(5, 25, 0, 50)  # gripper 40 % of the crop, dark background 40 %, table 20 %
    m, _ = pseudo_gt_mask(jnp.asarray(frames), jnp.zeros(40), jnp.ones(40, bool), crop)
    m = np.asarray(m)
    assert m[5:25, :20].all()
    assert not m[:5].any() and not m[25:].any() and not m[:, 20:].any()


# ----------------------------------------------------------------------------- pose recovery


# One set of options and one batch size (5 episodes) for every solve below: they share one
# compiled solver. Boolean IoU (supersample=1), so the reported loss is exactly 1 - IoU.
FAST = dict(crop=Crop(0, H, 0, W), max_iter=80, restarts=0, supersample=1)


def _oracle_batch(emb, n, seed):
    """n episodes whose target masks are our renders at known perturbed poses."""
    rng = np.random.default_rng(seed)
    K = emb.wrist_camera.K(H, W)
    T0 = emb.wrist_camera.T_ee_cam
    truths = [perturb(T0, rng, 0.006, 3.0) for _ in range(n)]
    masks = np.stack([_mask(emb, T, K) for T in truths])
    frames = rng.integers(0, 255, (n, 12, H, W, 3), dtype=np.uint8)
    episodes = [(f, np.zeros(12, np.float32)) for f in frames]
    return episodes, masks, truths, K, T0


def test_recovers_pose_from_exact_masks(emb):
    episodes, masks, truths, K, T0 = _oracle_batch(emb, 5, seed=3)
    res = calibrate_episodes(emb, episodes, K, T0, masks=masks, **FAST)
    T = np.stack([r.T_ee_cam for r in res])
    et0, _ = pose_errors(np.broadcast_to(T0, T.shape), np.stack(truths))
    iou = [(_mask(emb, r.T_ee_cam, K) & m).sum() / (_mask(emb, r.T_ee_cam, K) | m).sum()
           for r, m in zip(res, masks)]
    assert all(r.status == "ok" for r in res)
    assert min(iou) > 0.9, iou
    # better than where it started, and the loss is the reported 1 - IoU inside the crop
    assert np.median([r.loss for r in res]) < 0.1
    np.testing.assert_allclose([r.loss for r in res], 1 - np.array(iou), atol=0.02)
    assert et0.min() > 0  # the start really is off


def test_sharded_over_four_devices_matches_one(emb, tmp_path):
    episodes, masks, truths, K, T0 = _oracle_batch(emb, 5, seed=4)  # 5 episodes: padding to 8
    one = calibrate_episodes(emb, episodes, K, T0, masks=masks, **FAST)
    np.savez(tmp_path / "in.npz", frames=np.stack([f for f, _ in episodes]), masks=masks, K=K, T0=T0)
    script = textwrap.dedent(f"""
        import os, sys, json
        os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
        os.environ["JAX_PLATFORMS"] = "cpu"
        import cloak_jax, jax, numpy as np
        from cloak_jax import robots
        from cloak_jax.calibration import calibrate_episodes, Crop
        assert len(jax.local_devices()) == 4, jax.local_devices()
        d = np.load({str(tmp_path / "in.npz")!r})
        eps = [(f, np.zeros(len(f), np.float32)) for f in d["frames"]]
        res = calibrate_episodes(robots.load("franka_robotiq"), eps, d["K"], d["T0"], masks=d["masks"],
                                 crop=Crop(0, {H}, 0, {W}), max_iter=80, restarts=0, supersample=1)
        print(json.dumps([r.T_ee_cam.tolist() for r in res]))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    four = np.array(json.loads(out.stdout.strip().splitlines()[-1]))
    np.testing.assert_allclose(four, np.stack([r.T_ee_cam for r in one]), atol=1e-5)


# ----------------------------------------------------------------------------- bad input, outliers, table


def test_bad_episodes_are_flagged_and_never_stop_the_batch(emb):
    episodes, masks, truths, K, T0 = _oracle_batch(emb, 1, seed=5)
    good = episodes[0]
    rng = np.random.default_rng(6)
    no_open = (rng.integers(0, 255, (12, H, W, 3), dtype=np.uint8), np.ones(12, np.float32))
    black = (np.zeros((12, H, W, 3), np.uint8), np.zeros(12, np.float32))
    mismatch = (rng.integers(0, 255, (12, H, W, 3), dtype=np.uint8), np.zeros(9, np.float32))
    nan_g = (good[0], np.full(12, np.nan, np.float32))
    eps = [no_open, black, good, mismatch, nan_g]
    res = calibrate_episodes(emb, eps, K, T0, **FAST)
    st = [r.status for r in res]
    assert "open frames" in st[0]
    assert "empty pseudo-ground-truth" in st[1]
    assert st[2] == "ok" and res[2].n_evals > 0
    assert "different lengths" in st[3]
    assert "NaN" in st[4]
    for r in (res[0], res[1], res[3], res[4]):
        np.testing.assert_array_equal(r.T_ee_cam, T0)  # not calibrated: the initial pose, flagged
        assert not r.converged


def test_clear_errors(emb):
    K = emb.wrist_camera.K(H, W)
    T0 = emb.wrist_camera.T_ee_cam
    f = np.zeros((4, H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="outside the 45 x 80 image"):
        calibrate_episodes(emb, [(f, np.zeros(4))], K, T0, crop=Crop(30, 60, 0, 80))
    with pytest.raises(ValueError, match="same length"):
        calibrate_episode(emb, f, np.zeros(3), K, T0)
    with pytest.raises(ValueError, match="not calibrated: .*open frames"):
        calibrate_episode(emb, f, np.ones(4), K, T0)
    with pytest.raises(ValueError, match="frame size"):
        calibrate_episodes(emb, [(f, np.zeros(4)), (np.zeros((4, 10, 10, 3), np.uint8), np.zeros(4))], K, T0)
    with pytest.raises(ValueError, match="unknown calibration option"):
        calibrate_episodes(emb, [(f, np.zeros(4))], K, T0, max_iters=3)


def test_flag_outliers_drops_the_furthest_fraction():
    rng = np.random.default_rng(7)
    T0 = np.eye(4)
    res = []
    for i in range(100):
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3) * 1e-3 * (50 if i == 17 else 1)
        res.append(CalibrationResult(T, 0.05, True, 10, 20, 30, "ok"))
    res.append(CalibrationResult(np.eye(4), 1.0, False, 0, 0, 0, "only 0 open frames"))
    counts = flag_outliers(res, T0, fraction=0.01)
    assert counts["calibrated"] == 100 and counts["outliers"] >= 1
    assert res[17].outlier and not res[-1].outlier
    assert sum(r.outlier for r in res) <= 3  # ~1 % in translation, ~1 % in rotation (ties: none)


def test_table_rows_round_trip(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.03]
    res = [CalibrationResult(T, 0.04, True, 55, 130, 40, "ok"),
           CalibrationResult(np.eye(4), 1.0, False, 0, 0, 0, "only 1 open frames (g < 0.1); need 3")]
    path = write_table(tmp_path / "t.jsonl", res, episode_index=[3, 9])
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["episode_index"] for r in rows] == [3, 9]
    assert rows[0]["T_ee_cam_xyz"] == [0.01, -0.02, 0.03] and rows[0]["T_ee_cam_quat_wxyz"] == [1, 0, 0, 0]
    assert rows[0]["converged"] and rows[0]["iterations"] == 55 and not rows[0]["outlier"]
    assert rows[1]["status"].startswith("only 1 open")
