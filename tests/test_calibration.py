"""Silhouette Calibration: pseudo-GT on constructed scenes, pose recovery, sharding, bad input.

Small images (45 x 80) keep every solve a few seconds on CPU; the accuracy figures at DROID's
180 x 320 on >= 50 episodes are in docs/benchmarks.md (experiments/calibrate.py --synthetic).
"""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloak_jax import robots, transforms as tf
from cloak_jax.calibration import (CalibrationOptions, CalibrationResult, Crop, adapt_quantiles, calibrate_episode,
                                   calibrate_episodes, calibrate_scores, flag_outliers, mask_from_scores,
                                   pose_errors, pseudo_gt_mask, score_maps, soft_mask_from_scores, write_table)
from cloak_jax.calibration.pseudo_gt import closing, components_touching, dilate, opening, otsu_threshold, refine_mask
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


def _shadow_scene(rng, n=40, h=30, w=60):
    """Columns: [0, 18) gripper (dark, rigid), [18, 27) a static mid-grey shadow (rigid-ish,
    darker than the scene), [27, 60) bright moving scene. The gripper covers 30 % of the crop,
    so the spatial median of the intensity falls in the scene and the shadow passes both of the
    paper's median tests."""
    f = np.zeros((n, h, w, 3), np.float32)
    f[:, :, :18] = 20 + rng.normal(0, 1.0, (n, h, 18, 1))
    f[:, :, 18:27] = 140 + rng.normal(0, 5.0, (n, h, 9, 1))
    f[:, :, 27:] = rng.uniform(150, 250, (n, h, 33, 1))
    truth = np.zeros((h, w), bool)
    truth[:, :18] = True
    return np.clip(f, 0, 255).astype(np.uint8), truth


def test_otsu_refinement_drops_a_static_shadow():
    frames, truth = _shadow_scene(np.random.default_rng(8))
    n, h, w, _ = frames.shape
    crop = Crop(0, h, 0, w)
    args = (jnp.asarray(frames), jnp.zeros(n), jnp.ones(n, bool), crop)
    paper = np.asarray(pseudo_gt_mask(*args, otsu=())[0])
    assert paper[:, 18:27].mean() > 0.9, "the test has no teeth: the paper's rule should keep the shadow"
    np.testing.assert_array_equal(np.asarray(pseudo_gt_mask(*args)[0]), paper)  # default: the paper's rule
    m = np.asarray(pseudo_gt_mask(*args, otsu=("intensity", "std"))[0])
    np.testing.assert_array_equal(m, truth)
    assert not (m & ~paper).any(), "the refinement only removes pixels"
    # intensity alone removes the shadow too (its std passes the std split), std alone does not
    np.testing.assert_array_equal(np.asarray(pseudo_gt_mask(*args, otsu=("intensity",))[0]), truth)
    assert np.asarray(pseudo_gt_mask(*args, otsu="std")[0])[:, 18:27].mean() > 0.9


def test_otsu_threshold_splits_two_modes():
    rng = np.random.default_rng(9)
    x = np.r_[rng.normal(30, 5, 300), rng.normal(180, 10, 700)].astype(np.float32)
    t = float(otsu_threshold(jnp.asarray(x)))
    assert 60 < t < 140, t
    assert float(otsu_threshold(jnp.full(50, 7.0))) == 7.0  # constant: nothing lies below


def test_opening_removes_specks_and_keeps_solid_blobs():
    m = np.zeros((30, 40), bool)
    m[5, 5] = True  # isolated speck
    m[10:12, 30:32] = True  # 2 x 2 speck
    m[15:25, 10:20] = True  # solid blob
    m[20:30, 34:40] = True  # blob cut by the bottom-right corner of the crop
    m[2, 10:30] = True  # a 1-pixel strand
    out = np.asarray(opening(jnp.asarray(m), 3))
    expect = np.zeros_like(m)
    expect[15:25, 10:20] = True
    expect[20:30, 34:40] = True
    np.testing.assert_array_equal(out, expect)
    np.testing.assert_array_equal(np.asarray(opening(jnp.asarray(m), 1)), m)  # 1: off
    # away from the border it is the textbook opening
    import scipy.ndimage as ndi
    r = np.random.default_rng(10).uniform(size=(30, 40)) < 0.6
    r[:3], r[-3:], r[:, :3], r[:, -3:] = False, False, False, False
    np.testing.assert_array_equal(np.asarray(opening(jnp.asarray(r), 3)), ndi.binary_opening(r, np.ones((3, 3))))


def test_closing_fills_pinholes_and_thin_gaps():
    m = np.zeros((30, 40), bool)
    m[5:25, 5:15] = True
    m[5:25, 16:26] = True  # a 1-pixel gap at column 15
    m[10, 8] = False  # a pinhole
    out = np.asarray(closing(jnp.asarray(m), 3))
    expect = np.zeros_like(m)
    expect[5:25, 5:26] = True
    np.testing.assert_array_equal(out, expect)


def test_border_components_drop_interior_blobs():
    m = np.zeros((30, 40), bool)
    m[20:30, 5:10] = True  # enters through the bottom
    m[10:15, 20:25] = True  # interior blob: a dark static object
    m[0:4, 30:34] = True  # touches only the top
    m[12:16, 0:3] = True  # touches only the left
    m[19, 10] = True  # diagonal neighbour of the bottom blob's corner (8-connected)
    m[18, 11] = True
    keep = np.asarray(components_touching(jnp.asarray(m), "b"))
    expect = np.zeros_like(m)
    expect[20:30, 5:10] = True
    expect[19, 10] = expect[18, 11] = True
    np.testing.assert_array_equal(keep, expect)
    all4 = np.asarray(components_touching(jnp.asarray(m), "tblr"))
    expect[0:4, 30:34] = True
    expect[12:16, 0:3] = True
    np.testing.assert_array_equal(all4, expect)
    np.testing.assert_array_equal(np.asarray(components_touching(jnp.asarray(m), "")), m)
    # random masks: the union of the scipy labels that touch the chosen sides
    import scipy.ndimage as ndi
    rng = np.random.default_rng(11)
    for sides in ("b", "br", "tblr"):
        r = rng.uniform(size=(30, 40)) < 0.45
        lab, _ = ndi.label(r, np.ones((3, 3)))
        edge = set()
        for s in sides:
            edge |= set({"t": lab[0], "b": lab[-1], "l": lab[:, 0], "r": lab[:, -1]}[s].tolist())
        want = np.isin(lab, sorted(edge - {0}))
        np.testing.assert_array_equal(np.asarray(components_touching(jnp.asarray(r), sides)), want)


def test_refinements_jit_and_vmap_over_episodes():
    import jax
    rng = np.random.default_rng(12)
    scenes = [_shadow_scene(rng), _three_region_scene(rng)]
    frames = np.stack([f for f, _ in scenes])
    crop = Crop(0, 30, 0, 60)
    kw = dict(otsu=("intensity", "std"), open_px=3, close_px=3, border_sides="tblr")
    fn = jax.jit(jax.vmap(lambda f, g, v: pseudo_gt_mask(f, g, v, crop, **kw)))
    batch, cnt = fn(jnp.asarray(frames), jnp.zeros((2, 40)), jnp.ones((2, 40), bool))
    for i, (f, truth) in enumerate(scenes):
        one, _ = pseudo_gt_mask(jnp.asarray(f), jnp.zeros(40), jnp.ones(40, bool), crop, **kw)
        np.testing.assert_array_equal(np.asarray(batch[i]), np.asarray(one))
        assert (np.asarray(one) & truth).sum() / (np.asarray(one) | truth).sum() > 0.95
    assert np.asarray(cnt).tolist() == [40, 40]


def test_refinement_options_are_checked_and_reach_the_pseudo_gt(emb):
    m = jnp.zeros((8, 8), bool)
    with pytest.raises(ValueError, match="odd"):
        refine_mask(m, open_px=4)
    with pytest.raises(ValueError, match="tblr"):
        refine_mask(m, border_sides="x")
    f = jnp.zeros((4, 8, 8, 3), jnp.uint8)
    with pytest.raises(ValueError, match="otsu must name"):
        pseudo_gt_mask(f, jnp.zeros(4), jnp.ones(4, bool), Crop(0, 8, 0, 8), otsu=("mean",))
    assert CalibrationOptions().pseudo_gt_kwargs()["otsu"] == ()  # the paper's exact rule by default
    opts = CalibrationOptions(pgt_otsu=["intensity"])
    assert opts.pgt_otsu == ("intensity",) and hash(opts)  # hashable: the solver cache key
    assert CalibrationOptions(pgt_otsu="").pgt_otsu == ()
    # calibrate_episodes builds the pseudo-GT with the options: the gripper region of this
    # episode touches only the crop's bottom, so keeping top-touching components empties it
    # (Otsu on: the paper's rule alone keeps specks of the noisy background, some on the top row)
    rng = np.random.default_rng(13)
    fr = np.full((12, H, W, 3), 200, np.uint8)
    fr[:, :, :] = rng.uniform(150, 250, (12, H, W, 1)).astype(np.uint8)
    fr[:, 30:, 10:30] = 20
    K, T0 = emb.wrist_camera.K(H, W), emb.wrist_camera.T_ee_cam
    res = calibrate_episodes(emb, [(fr, np.zeros(12, np.float32))], K, T0, crop=Crop(0, H, 0, W),
                             pgt_otsu=("intensity", "std"), pgt_border_sides="t")
    assert "empty pseudo-ground-truth" in res[0].status
    gt, _ = pseudo_gt_mask(jnp.asarray(fr), jnp.zeros(12), jnp.ones(12, bool), Crop(0, H, 0, W),
                           **CalibrationOptions(pgt_otsu="intensity,std", pgt_border_sides="b").pseudo_gt_kwargs())
    gt = np.asarray(gt)
    assert gt[30:, 10:30].all() and not gt[:30].any()


# ----------------------------------------------------------------------------- pose recovery


# One set of static options and one batch size (5 episodes) for every solve below: they share one
# compiled solver (iteration limits, restarts, steps and tolerances are runtime values of it,
# `solve.RUNTIME_FIELDS`; a compile of it is ~2 min of CPU). Boolean IoU (supersample=1), so the
# reported loss is exactly 1 - IoU.
FAST = dict(crop=Crop(0, H, 0, W), max_iter=80, restarts=0, supersample=1)


def _oracle_batch(emb, n, seed):
    """n episodes whose target masks are our renders at known perturbed poses."""
    rng = np.random.default_rng(seed)
    K = emb.wrist_camera.K(H, W)
    T0 = emb.wrist_camera.T_ee_cam
    truths = [tf.perturb_pose(T0, rng, 0.006, 3.0, sampling="ball") for _ in range(n)]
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


def test_solves_that_differ_only_in_runtime_options_share_one_compile(emb):
    """Iteration limits, restarts, steps, tolerances and the seed are arguments of the compiled
    solver, not part of its cache key; what shapes the program (shrink capacity, starts,
    supersampling, adapted rounds on or off) is."""
    from cloak_jax.calibration.solve import RUNTIME_FIELDS, compiled_solver, static_options

    base = CalibrationOptions(**FAST)
    r, devs = mask_renderer(emb), tuple(jax.local_devices())
    solver = compiled_solver(r, H, W, static_options(base), devs)
    for kw in (dict(max_iter=40), dict(restarts=2, restart_max_iter=7), dict(step_mm=3.0, step_deg=1.0),
               dict(xatol=0.1, fatol=1e-3, seed=5), dict(pgt_adapt_step=0.25, pgt_adapt_restarts=1)):
        other = CalibrationOptions(**(FAST | kw))
        assert static_options(other) == static_options(base), kw
        assert compiled_solver(r, H, W, static_options(other), devs) is solver, kw
    for kw in (dict(shrink_capacity=1.0), dict(n_starts=2), dict(supersample=2), dict(pgt_adapt_rounds=0)):
        assert static_options(CalibrationOptions(**(FAST | kw))) != static_options(base), kw
    # any count of adapted rounds > 0 is one program
    assert static_options(CalibrationOptions(pgt_adapt_rounds=1)) == static_options(CalibrationOptions(pgt_adapt_rounds=3))
    assert set(RUNTIME_FIELDS) <= {f.name for f in dataclasses.fields(CalibrationOptions)}


def test_sharded_over_four_devices_matches_one(emb, tmp_path):
    """Same poses and step counts on 4 virtual devices without shrink compaction as on one device
    with it (1 of the 5 episodes may shrink per iteration), with an iteration limit that ends
    some episodes' solves: neither the device count nor the compaction may change a result.
    The one-device solve is `test_recovers_pose_from_exact_masks`'s compiled solver (only
    max_iter differs, a runtime value), so this test compiles only the 4-device one."""
    from cloak_jax.calibration.solve import compiled_solver, static_options

    episodes, masks, truths, K, T0 = _oracle_batch(emb, 5, seed=4)  # 5 episodes: padding to 8
    opts = dict(FAST, max_iter=40)
    assert CalibrationOptions(**opts).shrink_capacity < 1  # compaction on: 1 of 5 episodes
    one = calibrate_episodes(emb, episodes, K, T0, masks=masks, **opts)
    assert any(r.n_iter == 40 for r in one)  # the limit binds
    given = CalibrationOptions(**opts, pgt_adapt_rounds=0)  # given masks: no adapted rounds
    solver = compiled_solver(mask_renderer(emb), H, W, static_options(given), tuple(jax.local_devices()))
    assert solver._cache_size() == 1  # traced once, whatever max_iter (and test_recovers_pose's 80)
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
                                 crop=Crop(0, {H}, 0, {W}), max_iter=40, restarts=0, supersample=1,
                                 shrink_capacity=1.0)
        print(json.dumps([[r.T_ee_cam.tolist(), r.n_iter] for r in res]))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    four = json.loads(out.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(np.array([T for T, _ in four]), np.stack([r.T_ee_cam for r in one]), atol=1e-5)
    assert [n for _, n in four] == [r.n_iter for r in one]


def test_adapt_quantiles_is_the_best_pair_of_its_grid():
    """The histogram / 2-D prefix-sum search returns a pair whose mask's IoU with the reference
    equals the best of a brute-force search over the same grid (with Otsu on, too)."""
    rng = np.random.default_rng(0)
    h, w, bins = 12, 20, 16
    med = jnp.asarray(rng.uniform(0, 255, (h, w)), jnp.float32)
    std = jnp.asarray(rng.uniform(0, 40, (h, w)), jnp.float32)
    ref = jnp.asarray((np.asarray(med) < 90) & (np.asarray(std) < 25) | (rng.uniform(size=(h, w)) < 0.05))
    levels = np.arange(1, bins + 1) / bins
    for otsu in ((), ("intensity",)):
        def iou(qa, qs):
            m = np.asarray(mask_from_scores(med, std, (qa, qs), otsu=otsu))
            return (m & np.asarray(ref)).sum() / max((m | np.asarray(ref)).sum(), 1)
        brute = max(iou(a, b) for a in levels for b in levels)
        qa, qs = jax.jit(lambda m, s, r: adapt_quantiles(m, s, r, otsu=otsu, bins=bins))(med, std, ref)
        assert float(qa) in levels and float(qs) in levels
        assert iou(float(qa), float(qs)) == pytest.approx(brute, abs=1e-6), otsu
    # the paper's rule is the grid point (0.5, 0.5) of the same family
    np.testing.assert_array_equal(np.asarray(mask_from_scores(med, std)),
                                  (np.asarray(med) < np.median(np.asarray(med))) & (np.asarray(std) < np.median(np.asarray(std))))


def test_soft_mask_is_a_ramp_between_the_quantiles_and_tends_to_the_hard_mask():
    """soft_mask_from_scores: in [0, 1]; 1 below both (q - w) quantiles, 0 above either (q + w)
    quantile; an analytic ramp in between; the hard mask as w -> 0; Otsu gates it like the hard
    one; the mask-level refinements set its support."""
    rng = np.random.default_rng(3)
    med = jnp.asarray(rng.uniform(0, 255, (30, 40)), jnp.float32)
    std = jnp.asarray(rng.uniform(0, 40, (30, 40)), jnp.float32)
    q, w = (0.4, 0.6), 0.1
    soft = np.asarray(jax.jit(lambda m, s: soft_mask_from_scores(m, s, q, w))(med, std))
    m, s = np.asarray(med), np.asarray(std)
    lo_m, hi_m = np.quantile(m, [q[0] - w, q[0] + w])
    lo_s, hi_s = np.quantile(s, [q[1] - w, q[1] + w])
    assert soft.min() >= 0.0 and soft.max() <= 1.0
    assert np.all(soft[(m <= lo_m) & (s <= lo_s)] == 1.0) and np.all(soft[(m >= hi_m) | (s >= hi_s)] == 0.0)
    expect = np.clip((hi_m - m) / (hi_m - lo_m), 0, 1) * np.clip((hi_s - s) / (hi_s - lo_s), 0, 1)
    np.testing.assert_allclose(soft, expect, atol=1e-4)
    hard = np.asarray(mask_from_scores(med, std, q))
    thin = np.asarray(soft_mask_from_scores(med, std, q, 1e-4))
    assert np.mean((thin > 0.5) == hard) > 0.995
    gated = np.asarray(soft_mask_from_scores(med, std, q, w, otsu=("intensity",)))
    np.testing.assert_array_equal(gated[m >= float(otsu_threshold(med))], 0.0)
    # with a mask-level refinement the refined hard mask is the support: 1 on it, 0 beyond 1 px of
    # it (a dark, rigid block survives the 3 x 3 opening; the noise specks around it do not)
    med_b, std_b = med.at[5:20, 5:25].set(1.0), std.at[5:20, 5:25].set(0.5)
    refined = np.asarray(mask_from_scores(med_b, std_b, q, open_px=3))
    both = np.asarray(soft_mask_from_scores(med_b, std_b, q, w, open_px=3))
    assert refined[5:20, 5:25].all() and refined.sum() < np.asarray(mask_from_scores(med_b, std_b, q)).sum()
    assert np.all(both[refined] == 1.0) and np.all(both[~np.asarray(dilate(jnp.asarray(refined), 3))] == 0.0)
    assert np.any((both > 0) & ~refined)  # the ramp survives next to the support
    with pytest.raises(ValueError, match="pgt_soft"):
        CalibrationOptions(pgt_soft=0.7)
    assert CalibrationOptions.from_assignments(["pgt_soft=0.05", 'pgt_otsu=["std"]']) == CalibrationOptions(
        pgt_soft=0.05, pgt_otsu=("std",))
    for bad, msg in (("pgt_soft", "NAME=VALUE"), ("pgt_soft=abc", "not JSON"), ("pgt_sof=0.1", "did you mean 'pgt_soft'")):
        with pytest.raises(ValueError, match=msg):
            CalibrationOptions.from_assignments([bad])


def test_pseudo_gt_splits_into_score_maps_and_mask():
    rng = np.random.default_rng(1)
    frames, truth = _three_region_scene(rng)
    crop = Crop(0, 30, 0, 60)
    args = jnp.asarray(frames), jnp.zeros(len(frames)), jnp.ones(len(frames), bool), crop
    med, std, cnt = score_maps(*args)
    assert med.shape == std.shape == (30, 60) and int(cnt) == len(frames)
    for q in ((0.5, 0.5), (0.3, 0.7)):
        np.testing.assert_array_equal(np.asarray(pseudo_gt_mask(*args, quantiles=q)[0]),
                                      np.asarray(mask_from_scores(med, std, q)))
    with pytest.raises(ValueError, match="quantiles must be"):
        mask_from_scores(med, std, (0.0, 0.5))
    with pytest.raises(ValueError, match="pgt_adapt_rounds"):
        CalibrationOptions(pgt_adapt_rounds=-1)


def _scores_with_gripper(emb, T, K, rng):
    """Score maps of a gripper (dark, rigid) at pose T on a background whose intensity and std
    are independent noise: half the background passes each median, a quarter passes both."""
    m = _mask(emb, T, K)
    med = np.where(m, 20.0, rng.uniform(40, 200, m.shape))
    std = np.where(m, 2.0, rng.uniform(5, 60, m.shape))
    return med.astype(np.float32), std.astype(np.float32), m


def test_pose_adapted_rounds_fix_the_median_rule(emb):
    """The gripper covers ~15 % of this crop, so the paper's fixed medians let a quarter of the
    background through; re-picking the quantiles against our mask at the current pose removes
    it, and the pose found is closer to the truth."""
    rng = np.random.default_rng(7)
    K = emb.wrist_camera.K(H, W)
    T0 = emb.wrist_camera.T_ee_cam
    truths = [tf.perturb_pose(T0, rng, 0.006, 3.0, sampling="ball") for _ in range(5)]
    med, std, true = (np.stack(a) for a in zip(*[_scores_with_gripper(emb, T, K, rng) for T in truths]))
    paper = np.asarray(mask_from_scores(jnp.asarray(med[0]), jnp.asarray(std[0])))
    assert (paper & true[0]).sum() / (paper | true[0]).sum() < 0.6  # the fixed rule's target is poor
    n_open = np.full(5, 12)
    fixed = calibrate_scores(emb, med, std, n_open, K, T0, (H, W), pgt_adapt_rounds=0, **FAST)
    adapted = calibrate_scores(emb, med, std, n_open, K, T0, (H, W), pgt_adapt_rounds=2, **FAST)
    assert all(r.pgt_quantiles == (0.5, 0.5) for r in fixed)
    for r, m, s, t in zip(adapted, med, std, true):
        target = np.asarray(mask_from_scores(jnp.asarray(m), jnp.asarray(s), r.pgt_quantiles))
        assert (target & t).sum() / (target | t).sum() > 0.9, r.pgt_quantiles
        assert r.pgt_quantiles[0] < 0.5  # the gripper's share of the crop, not half of it
    def iou(rs):  # our mask at the found pose vs at the true pose
        return np.array([(_mask(emb, r.T_ee_cam, K) & t).sum() / (_mask(emb, r.T_ee_cam, K) | t).sum()
                         for r, t in zip(rs, true)])
    a, f = iou(adapted), iou(fixed)  # measured: adapted 0.977-0.989, fixed 0.67-0.97 (median 0.954)
    assert a.min() > 0.97 and a.min() > f.min(), (a, f)
    assert np.median(a) > np.median(f) + 0.02, (a, f)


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
    # A short solve: what is checked is which episodes are flagged and that the good one is solved
    # at all, not how well. The iteration limits, round and restart counts are runtime values of
    # the compiled solver (`solve.RUNTIME_FIELDS`), so this is the program of
    # test_pose_adapted_rounds_fix_the_median_rule (5 episodes, adapted rounds on) with ~30
    # iterations instead of up to 980 (80 + 2 rounds x 3 stages x 150) on a random-frame target.
    res = calibrate_episodes(emb, eps, K, T0, **dict(FAST, max_iter=20), pgt_adapt_rounds=1, restart_max_iter=10,
                             pgt_adapt_restarts=0)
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
    for bad, match in ((dict(restarts=-1), "restarts must be an int >= 0"), (dict(max_iter=0), "max_iter"),
                       (dict(n_starts=1.5), "n_starts"), (dict(shrink_capacity=0.0), "shrink_capacity"),
                       (dict(step_deg=0.0), "step_deg"), (dict(tau_open=0.0), "tau_open")):
        with pytest.raises(ValueError, match=match):  # before any solve, not a silently skipped one
            calibrate_episodes(emb, [(f, np.zeros(4))], K, T0, **bad)


def _rot_z(deg):
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def test_flag_outliers_drops_the_furthest_fraction():
    rng = np.random.default_rng(7)
    E = 250  # 2 % of 250: the 5 furthest in translation and the 5 furthest in rotation
    dist, ang = rng.permutation(E) * 1e-5, rng.permutation(E) * 0.01
    T_ref = np.stack([_rot_z(a) for a in rng.uniform(-5, 5, E)])  # one initial pose per episode
    res = []
    for i in range(E):
        T = T_ref[i] @ _rot_z(ang[i])
        T[:3, 3] += [dist[i], 0.0, 0.0]
        res.append(CalibrationResult(T, 0.05, True, 10, 20, 30, "ok"))
    res.insert(3, CalibrationResult(np.eye(4), 1.0, False, 0, 0, 0, "only 0 open frames"))
    T_ref = np.insert(T_ref, 3, np.eye(4) * 7, axis=0)  # the failed episode's row is not used
    counts = flag_outliers(res, T_ref, fraction=0.02)
    want = set(np.argsort(dist)[-5:]) | set(np.argsort(ang)[-5:])
    got = {i - (i > 3) for i, r in enumerate(res) if r.outlier}
    assert got == want and not res[3].outlier
    assert counts["calibrated"] == E and counts["outliers"] == len(want)
    assert counts["outliers_translation"] == 5 and counts["outliers_rotation"] == 5
    assert counts["translation_threshold_m"] == pytest.approx(np.sort(dist)[-6], abs=1e-9)
    # fewer than 1 / fraction episodes: none is 1 % of them; ties with the first kept are kept
    few = res[:50]
    assert flag_outliers(few, T_ref[:50], fraction=0.01)["outliers"] == 0
    assert not any(r.outlier for r in few)
    same = [CalibrationResult(np.eye(4), 0.05, True, 10, 20, 30, "ok") for _ in range(100)]
    assert flag_outliers(same, np.eye(4), fraction=0.01)["outliers"] == 0
    with pytest.raises(ValueError, match="one pose per result"):
        flag_outliers(res, T_ref[:10])
    with pytest.raises(ValueError, match="fraction"):
        flag_outliers(res, np.eye(4), fraction=1.5)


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


def test_figure_shows_the_pseudo_gt_the_solver_fitted(monkeypatch):
    """calibration_panels builds its pseudo-GT panel with the same refinements as the solver's
    target (the CalibrationOptions' pgt_* fields) and the result's adapted quantiles, not with
    pseudo_gt_mask's defaults."""
    from cloak_jax import robots
    from cloak_jax.figures import calibration as figure

    emb = robots.load("franka_robotiq")
    seen = {}
    real = figure.pseudo_gt_mask

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(figure, "pseudo_gt_mask", spy)
    opts = CalibrationOptions(pgt_open_px=3, pgt_otsu=("intensity",))
    rng = np.random.default_rng(0)
    # the file's image size: the panel's mask renders are `_mask`'s program (what is checked is
    # which options reach the pseudo-GT, not the picture)
    frames = rng.integers(0, 255, (4, H, W, 3), dtype=np.uint8)
    T = np.asarray(emb.wrist_camera.T_ee_cam)
    panel = figure.calibration_panels(emb, frames, np.zeros(4), emb.wrist_camera.K(H, W), T, T,
                                      options=opts, quantiles=(0.25, 0.75))
    assert panel.shape == (H, 4 * W, 3)
    np.testing.assert_array_equal(seen.pop("quantiles"), [0.25, 0.75])
    assert seen == opts.pseudo_gt_kwargs()


def test_cli_npz_episodes_keep_their_episode_index(tmp_path):
    """`calibrate.py --episodes` rows carry each file's episode_index (not its glob position):
    the training reader matches calibration rows to episodes by it."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("calibrate_cli", Path(__file__).parents[1] / "experiments" / "calibrate.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    arrays = dict(frames=np.zeros((2, 4, 4, 3), np.uint8), gripper=np.zeros(2), K=np.eye(3), T_ee_cam_init=np.eye(4))
    for name in ("ep_10.npz", "ep_2.npz"):  # lexical order puts 10 before 2
        np.savez(tmp_path / name, **arrays)
    np.savez(tmp_path / "droid_a.npz", episode_index=np.int64(7), **arrays)
    eps, idx = cli.load_npz_episodes(str(tmp_path / "*.npz"))
    assert idx == [2, 7, 10] and len(eps) == 3
    np.savez(tmp_path / "ep_0007.npz", **arrays)  # the same episode twice
    with pytest.raises(SystemExit, match="episode_index 7 also belongs to"):
        cli.load_npz_episodes(str(tmp_path / "*.npz"))
    np.savez(tmp_path / "nameless.npz", **arrays)
    with pytest.raises(SystemExit, match="no number in the file name"):
        cli.load_npz_episodes(str(tmp_path / "nameless.npz"))
