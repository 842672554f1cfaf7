"""Deployment (`cloak_jax.policy`): a saved run, loaded on the source and on an unseen target.

References: the training pipeline's validation masks (`MaskPipeline(train=False)`), the
rasterizer at the target's pose / calibration, the model's attention mask (pixels of masked
patches must not move the actions, pixels elsewhere must), the retargeting residuals through
the two tips, single `infer` episodes for the batched path (`infer_batch`), and a 2-step
trained run evaluated closed loop through experiments/evaluate.py (issue 22's whole path).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloak_jax import raster, retarget, robots
from cloak_jax.data.normalization import stats_to_json
from cloak_jax.letterbox import letterbox, letterbox_band, letterbox_intrinsics
from cloak_jax.policy import Policy
from cloak_jax.raster.render import perturb
from cloak_jax.sim.tasks import STAGE_NAMES
from cloak_jax.train import Checkpointer, MaskPipeline, get_config, init_state, make_optimizer
from cloak_jax.train.checkpoint import prepare_dir
from cloak_jax.train.source import toy_norm_stats

HW = (180, 320)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A debug_cloak run's checkpoint at step 0 (saving needs no train step). The init's
    adaRMSNorm gates are zero (openpi's: the action expert starts blind to the prefix), so every
    parameter is nudged to make the actions depend on the images and prompt, as a trained
    model's do."""
    path = tmp_path_factory.mktemp("run")
    config = get_config("debug_cloak").replace(dataset_dir=None, make_fixture=False, max_token_len=96,
                                               checkpoint_dir=str(path))
    prepare_dir(config)
    _, state = init_state(config, config.model_config(), make_optimizer(config))
    rs = np.random.default_rng(7)
    state = state.replace(params=jax.tree.map(
        lambda p: p + jnp.asarray(0.05 * rs.standard_normal(p.shape), p.dtype), state.params))
    ckpt = Checkpointer(path, 1)
    ckpt.save(0, state, {}, {"norm_stats": stats_to_json(toy_norm_stats())})
    ckpt.close()
    return path, config, state


def _obs(rs, q, prompt="pick up the red cube"):
    return {"wrist": rs.integers(0, 256, HW + (3,), dtype=np.uint8),
            "exterior": rs.integers(0, 256, HW + (3,), dtype=np.uint8), "qpos": q, "prompt": prompt}


def _arm_g(rs, emb):
    return emb.arm_home() + rs.uniform(-0.2, 0.2, len(emb.arm_joints)), float(rs.uniform(0.1, 0.9))


def test_on_the_source_the_policy_sees_validations_masks_and_never_its_masked_pixels(run_dir):
    path, config, state = run_dir
    pol = Policy.load(path, "franka_robotiq")
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), pol.params, state.params))
    src = pol.source
    rs = np.random.default_rng(0)
    arm, g = _arm_g(rs, src)
    obs = _obs(rs, np.asarray(src.qpos(arm, g)))
    out = pol.infer(obs)

    # the state is the robot's own (no retargeting on the source), the chunk is the source's
    np.testing.assert_allclose(out.source_state, np.r_[arm, g], atol=1e-5)
    np.testing.assert_allclose(out.actions, np.asarray(src.qpos(out.source_actions[:, :7], out.source_actions[:, 7])),
                               atol=1e-6)
    assert out.actions.shape == (config.model_config().action_horizon, src.nq)
    # masks: exactly validation's construction masks (MaskPipeline, train=False)
    wm = MaskPipeline(config)(jax.random.key(0), letterbox(obs["wrist"], 224, 224)[None],
                              jnp.asarray(np.r_[arm, g], jnp.float32)[None],
                              jnp.asarray(src.wrist_camera.T_ee_cam, jnp.float32)[None], train=False)
    np.testing.assert_array_equal(out.wrist, np.asarray(wm.wrist[0]))
    np.testing.assert_array_equal(out.wrist_mask, np.asarray(wm.mask[0]))
    np.testing.assert_array_equal(out.patch_mask, np.asarray(wm.patch_mask[0]))
    n_masked = int(out.patch_mask.sum())
    assert 10 < n_masked < 200, n_masked
    assert out.chunk_solve == "identity" and not out.chunk_resolved

    # the same call again after reset: the same output; without reset: a new noise draw
    pol.reset()
    again = pol.infer(obs)
    np.testing.assert_array_equal(again.source_actions, out.source_actions)
    assert not np.array_equal(pol.infer(obs).source_actions, out.source_actions)

    # pixels that land only inside masked patches after letterboxing never change the actions
    side = 224 // 14
    grid = out.patch_mask.reshape(side, side)
    masked_px = np.kron(grid, np.ones((14, 14), bool))
    inner = cv2.erode(masked_px.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    rows = np.round((np.arange(HW[0]) + 0.5) * 0.7 - 0.5).astype(int) + 49  # raw -> letterboxed (s = 224 / 320)
    cols = np.round((np.arange(HW[1]) + 0.5) * 0.7 - 0.5).astype(int)
    change = inner[rows[:, None], cols[None, :]]
    reach = np.asarray(letterbox(change, 224, 224))  # every letterboxed pixel a changed pixel feeds
    assert change.sum() > 500 and not (reach & ~masked_px).any()
    poked = dict(obs, wrist=np.where(change[..., None], 255 - obs["wrist"], obs["wrist"]).astype(np.uint8))
    pol.reset()
    hidden = pol.infer(poked)
    assert not np.array_equal(hidden.wrist, out.wrist)  # the model's input did change ...
    np.testing.assert_allclose(hidden.source_actions, out.source_actions, atol=1e-5)  # ... where it never looks
    # ... and the same change on the unmasked patches does (the test can fail)
    free = cv2.erode((~masked_px).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    visible = free[rows[:, None], cols[None, :]]
    pol.reset()
    seen = pol.infer(dict(obs, wrist=np.where(visible[..., None], 255 - obs["wrist"], obs["wrist"]).astype(np.uint8)))
    assert np.abs(seen.source_actions - out.source_actions).max() > 1e-4


def test_on_a_target_it_masks_the_target_at_its_calibration_and_retargets_through_the_tips(run_dir):
    path, config, _ = run_dir
    src, umi = robots.load("franka_robotiq"), robots.load("franka_umi")
    rs = np.random.default_rng(1)
    T = perturb(np.asarray(umi.wrist_camera.T_ee_cam), rs, 0.01, 3.0)  # a "calibrated" pose, not the nominal
    pol = Policy.load(path, umi, T_ee_cam=T)
    arm, g = _arm_g(rs, umi)
    q = np.asarray(umi.qpos(arm, g))
    out = pol.infer(_obs(rs, q))

    K = np.asarray(letterbox_intrinsics(umi.wrist_camera.K(*HW), *HW, 224, 224), np.float32)
    band = np.asarray(letterbox_band(*HW, 224, 224))
    ref = np.asarray(raster.render_mask(umi, q[None], T[None].astype(np.float32), K, 224, 224,
                                        config.mask_dilate_px))[0] & band
    np.testing.assert_array_equal(out.wrist_mask, ref)
    nominal = np.asarray(raster.render_mask(umi, q[None], np.asarray(umi.wrist_camera.T_ee_cam, np.float32)[None], K,
                                            224, 224, config.mask_dilate_px))[0] & band
    assert (nominal != ref).sum() > 200  # the calibration matters, and is the one used

    # state: the source's tips at the target's; actions: the target's tips at the chunk's
    r = retarget.tip_residuals(src, out.q_src, umi, q)
    assert float(np.max(r.pos)) < 2e-3, r.pos
    np.testing.assert_allclose(out.state_tip_err, float(np.max(r.pos)), rtol=1e-5)
    # the chunk: src2trg chained from the target's current qpos (not from the source's state; the
    # solver's accuracy on smooth chunks: tests/test_retarget.py; this model's chunks jump ~0.3 rad)
    chunk = np.asarray(src.qpos(out.source_actions[:, :7], out.source_actions[:, 7]))
    np.testing.assert_allclose(out.actions, np.asarray(retarget.src2trg(src, umi, chunk[None], q[None])[0]), atol=1e-6)
    assert out.chunk_solve == "chained" and not out.chunk_resolved  # within max_chunk_tip_err: not re-solved
    r = retarget.tip_residuals(src, chunk, umi, out.actions)
    assert float(np.median(r.pos)) < 1e-2, r.pos
    np.testing.assert_allclose(out.chunk_tip_err, np.max(r.pos, axis=-1), rtol=1e-5)
    lo, hi = umi.arm_range[:, 0], umi.arm_range[:, 1]
    assert np.all((out.arm >= lo - 1e-6) & (out.arm <= hi + 1e-6))
    np.testing.assert_array_equal(out.arm, out.actions[:, :7])
    # the next step warm-starts trg2src from this one's source qpos
    assert np.array_equal(pol._episode.q_src_prev, out.q_src)

    # an episode's first state, at home fully open: one solve from the cold guess leaves 4.15 mm;
    # the runtime's FIRST_SOLVES warm calls converge to the ~2 mm the two openings allow (UMI 90.0 mm
    # apart, the Robotiq at most 86.0: 2 mm a tip)
    home = np.asarray(umi.qpos(umi.arm_home(), 0.0))
    pol.reset()
    first = pol.source_qpos(home)
    one = np.asarray(retarget.trg2src(umi, src, home[None], pol._first_guess(home)[None])[0])
    err_one = float(np.max(retarget.tip_residuals(src, one, umi, home).pos))
    err_first = float(np.max(retarget.tip_residuals(src, first, umi, home).pos))
    assert err_one > 3e-3 and err_first < 2.2e-3, (err_one, err_first)


def test_bad_observations_and_options_are_named(run_dir):
    path, _, _ = run_dir
    pol = Policy.load(path, "franka_robotiq")
    rs = np.random.default_rng(2)
    good = _obs(rs, np.asarray(pol.source.qpos(pol.source.arm_home(), 0.5)))
    cases = [({k: v for k, v in good.items() if k != "prompt"}, "lacks \\['prompt'\\]"),
             (dict(good, wrist=good["wrist"].astype(np.float32)), "uint8 RGB image"),
             (dict(good, wrist=good["wrist"][None]), "no batch axis"),
             (dict(good, qpos=good["qpos"][:8]), "nq = 13"),
             (dict(good, qpos=np.full(13, np.nan)), "NaN"),
             (dict(good, prompt="  "), "non-empty string"),
             (dict(good, wrist=np.transpose(good["wrist"], (1, 0, 2)).copy()), "would pad columns"),
             (dict(good, wrist=np.zeros((180, 330, 3), np.uint8)), "would pad columns")]
    for obs, msg in cases:
        with pytest.raises(ValueError, match=msg):
            pol.infer(obs)
    with pytest.raises(ValueError, match="retarget_options"):
        Policy.load(path, "franka_umi", retarget_options={"wirst": "initial"})
    with pytest.raises(ValueError, match="not a rigid transform"):
        Policy.load(path, "franka_umi", T_ee_cam=np.eye(4) * 2)
    with pytest.raises(ValueError, match="grip must be"):
        Policy.load(path, "franka_umi", retarget_options={"grip": "jaw"})
    with pytest.raises(ValueError, match="no such platform"):
        Policy.load(path, "franka_umi", retarget_options={"device": "tpu"})
    with pytest.raises(ValueError, match="max_chunk_tip_err"):
        Policy.load(path, "franka_umi", max_chunk_tip_err=0.0)
    with pytest.raises(FileNotFoundError, match="run.json"):
        Policy.load(path / "nothing", "franka_umi")
    with pytest.raises(ValueError, match="pad_batch"):
        Policy.load(path, "franka_robotiq", pad_batch=0)
    # the batched path: episodes first, one index per observation, one image size per call
    with pytest.raises(RuntimeError, match="reset_batch"):
        pol.infer_batch([good])
    pol.reset_batch(2)
    for obs, which, msg in [([good, good], [0], "2 observations but 1"), ([good, good], [1, 1], "distinct"),
                            ([good], [2], "in 0 .. 1"),
                            ([good, dict(good, exterior=np.zeros((90, 160, 3), np.uint8))], None, "several sizes"),
                            ([good, dict(good, prompt="")], None, "non-empty string")]:
        with pytest.raises(ValueError, match=msg):
            pol.infer_batch(obs, which)
    with pytest.raises(ValueError, match="2 seeds for 3"):
        pol.reset_batch(3, seeds=[0, 1])
    if _loads("yam"):  # another arm needs its base pose
        with pytest.raises(ValueError, match="mount_at_home"):
            Policy.load(path, "yam")


def test_state_tokens_false_prompts_without_the_state_and_only_for_a_state_dropout_run(run_dir):
    """On the source the wrist mask depends only on the gripper, so with the same images, prompt,
    g and seed, two arm poses give one chunk without state tokens and two chunks with them."""

    from cloak_jax import runs
    from cloak_jax.data.normalization import stats_from_json

    path, _, _ = run_dir
    spec = runs.read_run(path)
    assert spec.state_dropout == 0.0
    with pytest.raises(ValueError, match="never saw a prompt without its state"):
        Policy.load(path, "franka_robotiq", state_tokens=False)
    graphdef, params, extra, _ = runs.load_checkpoint(spec)
    stats = stats_from_json(extra["norm_stats"])
    dropped = dataclasses.replace(spec, state_dropout=0.5)
    rs = np.random.default_rng(5)
    src = robots.load("franka_robotiq")
    base = _obs(rs, None)
    poses = [src.qpos(src.arm_home() + d, 0.4) for d in (0.0, 0.3)]
    chunks = {}
    for state_tokens in (True, False):
        pol = Policy(dropped, graphdef, params, stats, "franka_robotiq", state_tokens=state_tokens)
        chunks[state_tokens] = []
        for q in poses:
            pol.reset(seed=0)
            chunks[state_tokens].append(pol.infer(dict(base, qpos=np.asarray(q))).source_actions)
    np.testing.assert_allclose(chunks[False][0], chunks[False][1], atol=1e-6)
    assert np.abs(chunks[True][0] - chunks[True][1]).max() > 1e-3


def test_a_delta_actions_run_adds_the_source_state_back(run_dir):
    """A delta_actions run's chunk is relative to the state: without state tokens (a state-dropout
    run) and on the source (whose mask depends only on g), moving the arm by d moves the whole
    chunk's arm targets by exactly d and leaves the gripper's alone."""

    from cloak_jax import runs
    from cloak_jax.data.normalization import Stats, stats_from_json

    path, _, _ = run_dir
    spec = runs.read_run(path)
    assert spec.delta_actions is False  # a run.json of before the field reads as absolute
    graphdef, params, extra, _ = runs.load_checkpoint(spec)
    stats = stats_from_json(extra["norm_stats"])
    small = np.array([0.05] * 7 + [0.5], np.float32)  # deltas of +-5 cm-ish rad: no joint limit is reached
    stats["actions"] = Stats(mean=np.zeros(8, np.float32), std=small, q01=np.r_[-small[:7], 0.0].astype(np.float32),
                             q99=np.r_[small[:7], 1.0].astype(np.float32))
    delta = dataclasses.replace(spec, state_dropout=0.5, delta_actions=True)
    pol = Policy(delta, graphdef, params, stats, "franka_robotiq", state_tokens=False)
    src = robots.load("franka_robotiq")
    base = _obs(np.random.default_rng(5), None)
    d = np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.1, 0.3])
    outs = []
    for q in (src.arm_home(), src.arm_home() + d):
        pol.reset(seed=0)
        outs.append(pol.infer(dict(base, qpos=np.asarray(src.qpos(q, 0.4)))))
    a0, a1 = outs[0].source_actions, outs[1].source_actions
    np.testing.assert_allclose(a1[:, :7] - a0[:, :7], np.broadcast_to(d, (len(a0), 7)), atol=1e-4)
    np.testing.assert_allclose(a1[:, 7], a0[:, 7], atol=1e-6)
    assert np.abs(a0[:, :7] - outs[0].source_state[:7]).max() < 0.5  # near its state (read as absolute: ~2 rad off)


def test_a_chunk_that_jumps_is_resolved_unchained_and_the_better_solve_returned(run_dir):
    """A chained src2trg whose worst step is over max_chunk_tip_err (5 cm) is not returned
    silently: the chunk is re-solved with every step from the current qpos, the solve with the
    smaller worst-step tip residual is kept, and the output says which. The chunk: the elbow
    jumps 1.5 rad mid-chunk (the quickstart's untrained chunks jump so)."""
    path, config, _ = run_dir
    src, umi = robots.load("franka_robotiq"), robots.load("franka_umi")
    pol = Policy.load(path, umi)
    assert pol.max_chunk_tip_err == 0.05
    H = config.model_config().action_horizon
    arm = src.arm_home() + 0.1
    q = np.asarray(umi.qpos(arm, 0.4), np.float64)
    a = np.tile(arm, (H, 1))
    a[H // 2:, 3] -= 1.5  # the elbow jumps mid-chunk
    chunk = np.asarray(src.qpos(a, np.full(H, 0.4)), np.float64)
    ref, err = {}, {}
    for chain in (True, False):
        ref[chain] = np.asarray(retarget.src2trg(src, umi, chunk[None], q[None], chain=chain)[0])
        err[chain] = np.max(retarget.tip_residuals(src, chunk, umi, ref[chain]).pos, axis=-1)
    assert err[True].max() > 0.05, err[True]  # the chained IK is left behind: the case the fallback is for
    q_out, e_out, solve, resolved = pol.target_chunk(chunk, q)
    best = bool(err[True].max() <= err[False].max())  # True: the chained solve is kept
    assert resolved and solve == ("chained" if best else "unchained")
    np.testing.assert_allclose(q_out, ref[best], atol=1e-6)
    np.testing.assert_allclose(e_out, err[best], rtol=1e-5)
    assert e_out.max() == pytest.approx(min(err[True].max(), err[False].max()), rel=1e-5)
    pol.max_chunk_tip_err = np.inf  # never re-solve: the chained solve, as before the fallback
    q_out, e_out, solve, resolved = pol.target_chunk(chunk, q)
    assert (solve, resolved) == ("chained", False)
    np.testing.assert_allclose(q_out, ref[True], atol=1e-6)


def test_src2trg_iters_reaches_the_solver_and_bad_values_are_refused(run_dir, monkeypatch):
    """retarget_options src2trg_iters sets the LM iterations of every chunk solve (chained and the
    unchained re-solve alike) and nothing else; trg2src keeps its own. Non-integers, bools and
    values < 1 are refused by name."""
    path, _, _ = run_dir
    for bad in (0, -3, 2.5, True, "60"):
        with pytest.raises(ValueError, match="src2trg_iters must be an int >= 1"):
            Policy.load(path, "franka_umi", retarget_options={"src2trg_iters": bad})
    pol = Policy.load(path, "franka_umi", retarget_options={"src2trg_iters": 7, "chain": False})
    assert pol.src2trg_weights == dataclasses.replace(retarget.SRC2TRG, n_iters=7)
    assert "src2trg_iters" not in pol.options  # not passed on to trg2src
    seen = []

    def fake(source, target, q_src_chunk, q_trg_now, *, weights, chain, **kw):
        seen.append((weights.n_iters, chain))
        return np.repeat(np.asarray(q_trg_now)[:, None], q_src_chunk.shape[1], axis=1)

    monkeypatch.setattr(retarget, "src2trg", fake)
    src, umi = robots.load("franka_robotiq"), robots.load("franka_umi")
    q = np.asarray(umi.qpos(src.arm_home(), 0.4), np.float64)
    chunk = np.asarray(src.qpos(np.tile(src.arm_home(), (4, 1)), np.full(4, 0.4)), np.float64)
    pol._src2trg(chunk[None], q[None], False)
    assert seen == [(7, False)]
    assert Policy.load(path, "franka_umi").src2trg_weights is retarget.SRC2TRG  # the default budget


def _loads(name):
    try:
        robots.load(name)
        return True
    except robots.MissingAssetWheel:
        return False


def test_infer_batch_equals_one_infer_episode_per_environment(run_dir):
    """Three episodes on the UMI in one batched call per step equal three single-`infer` episodes
    (same seeds, same observations): images and masks exactly, the rest to the float rounding of
    batched XLA computations (model, trg2src, src2trg). A finished episode is left out of the
    second call (padded to the batch: no recompile)."""
    path, _, _ = run_dir
    umi = robots.load("franka_umi")
    rs = np.random.default_rng(4)
    prompts = ["pick up the red cube", "put the marker in the bowl", "fold the towel"]
    steps = [[_obs(rs, np.asarray(umi.qpos(*_arm_g(rs, umi))), p) for p in prompts] for _ in range(2)]
    steps[0][1] = steps[0][0]  # episodes 0 and 1 start from the same observation, with other seeds
    seeds = [0, 1, 0]
    pol = Policy.load(path, umi)
    pol.reset_batch(3, seeds=seeds)
    batched = [pol.infer_batch(steps[0]), pol.infer_batch([steps[1][0], steps[1][2]], which=[0, 2])]
    assert pol._sample_batch._cache_size() == 1  # 3 rows, then 2 padded to 3: one trace
    assert [e.calls for e in pol._episodes] == [2, 1, 2]
    single = Policy.load(path, umi)
    for i, seed in enumerate(seeds):
        single.reset(seed=seed)
        outs = [single.infer(steps[0][i])] + ([single.infer(steps[1][i])] if i != 1 else [])
        got = [batched[0][i]] + ([batched[1][i // 2]] if i != 1 else [])
        for a, b in zip(got, outs):
            for f in ("wrist", "wrist_mask", "patch_mask"):  # exact: uint8 / bool
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
            for f, tol in (("q_src", 1e-5), ("source_state", 1e-5), ("source_actions", 1e-4), ("actions", 1e-4),
                           ("arm", 1e-4), ("gripper", 1e-4), ("chunk_tip_err", 1e-5)):
                np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=tol, rtol=0, err_msg=f)
            assert abs(a.state_tip_err - b.state_tip_err) < 1e-5
            assert (a.chunk_solve, a.chunk_resolved) == (b.chunk_solve, b.chunk_resolved)
    # the same observation under another seed: the same state, another noise draw
    a, b = batched[0][:2]
    np.testing.assert_array_equal(a.q_src, b.q_src)
    assert np.abs(a.source_actions - b.source_actions).max() > 1e-3


def _evaluate_module():
    spec = importlib.util.spec_from_file_location("evaluate", Path(__file__).parents[1] / "experiments" / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_two_step_trained_debug_run_evaluates_closed_loop(tmp_path):
    """Issue 22's path end to end on CPU: two train steps of the debug model (toy frames,
    `cloak_jax.train.train`), then experiments/evaluate.py's code (in process) runs that run's
    checkpoint closed loop for one pick-and-place trial on the source and on the UMI. The rows
    carry every field; a second evaluation gives the same rows (determinism).

    Compile cost (issue 24): nearly all of this test is XLA compiles, so it reuses programs
    other tests compile, through the run-wide persistent cache and this process's jit caches.
    The toy frames are the training tests' session ones (tests/train/conftest.py's `toy`: the
    same `toy_frames` call, so the same rasterizer program); `ema_decay=0.9` makes the train
    step tests/train/test_resume.py's program (same HLO: checked by lowering both); the
    evaluation's policy calls are padded to 3 rows (`--batch 3`), the shape of
    `test_infer_batch_equals_one_infer_episode_per_environment`'s sampler and UMI pieces."""
    from cloak_jax.train import train
    from cloak_jax.train.loop import Data
    from cloak_jax.train.source import ArrayIterator, toy_frames

    run = tmp_path / "debug_run"
    config = get_config("debug_cloak").replace(
        dataset_dir=None, make_fixture=False, max_token_len=96, checkpoint_dir=str(run), num_train_steps=2,
        save_interval=2, log_interval=1, val_interval=0, num_val_batches=0, progress=False, ema_decay=0.9)
    frames = toy_frames(3, 8, max_token_len=96, seed=0, dilate_px=2, chunk=4)  # = tests/train's `toy`
    data = Data(ArrayIterator(frames, config.batch_size, seed=0), [],
                extra={"norm_stats": stats_to_json(toy_norm_stats())})  # what the toy source keeps (make_data)
    rows = train(config, data)
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["loss"]) for r in rows)
    evaluate = _evaluate_module()
    args = ["--run", str(run), "--embodiments", "franka_robotiq", "franka_umi", "--tasks", "pick_place",
            "--first", "1", "--max-steps", "8", "--batch", "3"]
    recs = {}
    for k in ("a", "b"):
        evaluate.main(args + ["--out", str(tmp_path / k)])
        recs[k] = [json.loads(x) for x in (tmp_path / k / "results.jsonl").read_text().splitlines()]
    a, b = recs["a"], recs["b"]
    assert [(r["embodiment"], r["trial"], r["task"], r["method"]) for r in a] == [
        ("franka_robotiq", "pick_place/000", "pick_place", "debug_run"),
        ("franka_umi", "pick_place/000", "pick_place", "debug_run")]
    H = config.model_config().action_horizon  # 4: the 8 steps take two queries
    for r in a:
        assert set(r) == {"trial", "task", "embodiment", "method", "prompt", "stages", "highest", "n_stages",
                          "progression", "success", "steps", "queries", "wall_s", "policy_s", "first_query_s"}
        assert r["steps"] == 8 and r["queries"] == 8 // H and r["n_stages"] == 4
        assert [s["name"] for s in r["stages"]] == list(STAGE_NAMES["pick_place"])
        assert all(s["step"] is None or 1 <= s["step"] <= 8 for s in r["stages"])
        assert r["progression"] == r["highest"] / 4 and isinstance(r["success"], bool) and r["prompt"]
    timing = ("wall_s", "policy_s", "first_query_s")
    strip = lambda rs: [{k: v for k, v in r.items() if k not in timing} for r in rs]  # noqa: E731
    assert strip(a) == strip(b)
    for f in ("table.md", "table.csv", "bars.png", "filmstrips/franka_umi_pick_place.png"):
        assert (tmp_path / "a" / f).is_file(), f
    assert "debug_run" in (tmp_path / "a" / "table.md").read_text()
