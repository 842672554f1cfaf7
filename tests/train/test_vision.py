"""Vision pre-training (cloak_jax.train.vision) and its labels (cloak_jax.sim.labels): projections
land where the camera model says, a few steps lower the objective, and `--init-vision` puts the
saved ViT into a fresh run's model exactly (a ViT of another shape is refused)."""

from __future__ import annotations

import numpy as np
import pytest

from cloak_jax import scene
from cloak_jax import transforms as tf
from cloak_jax.sim import labels, trials
from cloak_jax.sim.tasks import TASKS


def test_patch_of_is_the_pinhole_projection():
    """A point on the optical axis lands on the centre patches; one off to the right, in the right
    column; behind the camera or off the frame: -1."""
    eye = np.array([0.0, 0.0, 1.0])
    T = tf.make_T(tf.look_at_cv(eye, [0.0, 0.0, 0.0], [0, 1, 0]), eye)
    K = np.array([[100.0, 0, 111.5], [0, 100.0, 111.5], [0, 0, 1]])  # 224 x 224, centre at 111.5
    p = labels.patch_of(np.array([[0, 0, 0], [0.5, 0, 0], [0, 0, 2.0], [5.0, 0, 0]]), T, K)
    r, c = divmod(int(p[0]), 16)
    assert (r, c) in {(7, 7), (7, 8), (8, 7), (8, 8)}
    u = 111.5 + 100 * 0.5  # x = 0.5 at depth 1: u = cx + f x / z (the camera's x is the world's x here, or -x)
    assert int(p[1]) % 16 in {int((u + 0.5) // 14), int((223 - u + 0.5) // 14)} and int(p[1]) // 16 == r
    assert p[2] == -1 and p[3] == -1


def test_scene_labels_put_every_target_in_the_wrist_frame():
    ts = [trials.make_trial(t, trials.DATA_SEED_BASE + 7, i) for i in range(2) for t in TASKS]
    colors, kinds = labels.vocab(ts)
    lab = labels.scene_labels(ts, "wrist", colors, kinds, list(TASKS))
    assert (lab["object_patch"][:, 0] >= 0).all()  # the prompt's object is in view at home
    np.testing.assert_array_equal(lab["object_codes"][:, 0], lab["code"])
    assert lab["code"].shape == (8, len(TASKS) + len(colors) + len(kinds))
    ext = labels.scene_labels(ts, "exterior", colors, kinds, list(TASKS))
    assert (ext["object_patch"][:, 0] >= 0).all() and scene.HEIGHT == 180


def test_pretrain_then_init_vision_loads_it_into_a_fresh_run(tmp_path):
    import jax
    from flax import nnx

    from cloak_jax.model import get_config
    from cloak_jax.train import TrainConfig
    from cloak_jax.train.step import init_state, make_optimizer
    from cloak_jax.train.vision import load_vit, pretrain, save_vit

    rs = np.random.default_rng(0)
    ts = [trials.make_trial(t, trials.DATA_SEED_BASE + 7, i) for i in range(2) for t in TASKS]
    colors, kinds = labels.vocab(ts)
    lab = labels.scene_labels(ts, "wrist", colors, kinds, list(TASKS))
    imgs = rs.integers(0, 256, (len(ts), 224, 224, 3), dtype=np.uint8)  # labels are what is tested, not vision
    mc = get_config("debug")
    vit, head, hist = pretrain(mc, imgs, lab, imgs[:4], {k: v[:4] for k, v in lab.items()}, steps=6, batch_size=4,
                               evals=2, progress=False)
    assert [h["step"] for h in hist] == [3, 6] and all(np.isfinite(h["loss"]) for h in hist)
    assert 0.0 <= hist[-1]["held_out_hit_rate"] <= 1.0
    path = save_vit(vit, tmp_path / "vit.npz", {"model": "debug"})

    config = TrainConfig(variant="cloak", model="debug", init_vision=str(path))
    graphdef, state = init_state(config, config.model_config(), make_optimizer(config))
    model = nnx.merge(graphdef, state.params)
    saved = dict(nnx.to_flat_state(nnx.state(vit, nnx.Param)))
    got = dict(nnx.to_flat_state(nnx.state(model.img, nnx.Param)))
    assert saved.keys() == got.keys()
    for k in saved:
        np.testing.assert_array_equal(np.asarray(got[k].get_value()), np.asarray(saved[k].get_value()), err_msg=str(k))
    g2, s2 = init_state(TrainConfig(variant="cloak", model="debug"), config.model_config(), make_optimizer(config))
    plain = nnx.merge(g2, s2.params)
    k0 = next(iter(saved))
    assert not np.array_equal(np.asarray(dict(nnx.to_flat_state(nnx.state(plain.img, nnx.Param)))[k0].get_value()),
                              np.asarray(saved[k0].get_value()))  # without it: the random init
    with pytest.raises(ValueError, match="does not fit this model's ViT"):
        load_vit(get_config("tiny").create(jax.random.key(0)).img, path)
    with pytest.raises(ValueError, match="give one"):
        TrainConfig(variant="cloak", model="pi05", init_vision=str(path), init_weights="x")


def test_vision_lr_scale_scales_only_the_vit_updates():
    """`vision_lr_scale`: the ViT's (`Pi05.img`) AdamW updates times the scale (0: frozen), every
    other parameter's update exactly the plain optimizer's; out of [0, 1] is refused."""
    import jax
    from flax import nnx

    from cloak_jax.train import TrainConfig
    from cloak_jax.train.step import in_vision, make_optimizer

    mc = TrainConfig(model="debug").model_config()
    params = nnx.state(mc.create(jax.random.key(0)), nnx.Param)
    leaves = jax.tree.leaves(params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    grads = jax.tree.unflatten(jax.tree.structure(params), [jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])

    def updates(scale):
        tx = make_optimizer(TrainConfig(model="debug", vision_lr_scale=scale))
        u, _ = tx.update(grads, tx.init(params), params)
        return jax.tree_util.tree_flatten_with_path(u)[0]

    plain, frozen, half = updates(1.0), updates(0.0), updates(0.5)
    n_vit = 0
    for (path, p), (_, f), (_, h) in zip(plain, frozen, half):
        if in_vision(path):
            n_vit += 1
            assert np.all(np.asarray(f) == 0), path
            np.testing.assert_allclose(np.asarray(h), 0.5 * np.asarray(p), rtol=1e-6, atol=1e-9, err_msg=str(path))
        else:
            np.testing.assert_array_equal(np.asarray(f), np.asarray(p), err_msg=str(path))
    assert 0 < n_vit < len(plain)  # both kinds present: the labels found the ViT and only it
    assert any(np.any(np.asarray(p) != 0) for path, p in plain if in_vision(path))
    with pytest.raises(ValueError, match="vision_lr_scale must be in"):
        TrainConfig(vision_lr_scale=1.5)


def test_pretrain_with_a_frozen_vit_trains_the_head_alone():
    """`pretrain(vit=..., freeze_vit=True)`: the given ViT's params come back unchanged (the probe of a
    trained policy's encoder, docs/sim/probe_policy_vit.py), while without freezing they move."""
    import jax
    from flax import nnx

    from cloak_jax.model import get_config
    from cloak_jax.train.vision import pretrain

    rs = np.random.default_rng(1)
    ts = [trials.make_trial(t, trials.DATA_SEED_BASE + 7, i) for i in range(2) for t in TASKS]
    colors, kinds = labels.vocab(ts)
    lab = labels.scene_labels(ts, "wrist", colors, kinds, list(TASKS))
    imgs = rs.integers(0, 256, (len(ts), 224, 224, 3), dtype=np.uint8)
    mc = get_config("debug")

    def flat(m):
        return {k: np.asarray(v.get_value()) for k, v in nnx.to_flat_state(nnx.state(m, nnx.Param))}

    for freeze in (True, False):
        vit = mc.create(jax.random.key(3)).img
        before = flat(vit)
        got, head, hist = pretrain(mc, imgs, lab, imgs[:4], {k: v[:4] for k, v in lab.items()}, steps=4, batch_size=4,
                                   evals=1, progress=False, vit=vit, freeze_vit=freeze)
        assert got is vit and np.isfinite(hist[-1]["loss"])
        moved = [k for k, v in flat(vit).items() if not np.array_equal(v, before[k])]
        assert (moved == []) if freeze else len(moved) > 0, (freeze, moved[:3])


def test_task_mean_rmse_is_the_per_task_mean_predictor():
    """The localization floor: each held-out scene predicted at its task's training mean (analytic case)."""
    train = {"xy": np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 4.0]]), "task": np.array([0, 0, 1])}
    held = {"xy": np.array([[1.0, 3.0], [0.0, 1.0]]), "task": np.array([0, 1])}  # errors 3 and 3
    assert labels.task_mean_rmse(train, held) == pytest.approx(3.0)


def test_pretrain_vlm_then_init_vision_loads_vit_and_backbone_not_the_expert(tmp_path):
    """`pretrain_vlm` (the prompt grounded by the backbone) moves the ViT and the backbone but not the
    action expert; `save_vlm` + `--init-vision` put exactly those two into a fresh run (the expert keeps
    the run's own init), and a file of another model is refused before anything is written."""
    import jax
    from flax import nnx

    from cloak_jax.model import get_config
    from cloak_jax.train import TrainConfig
    from cloak_jax.train.grounding import pretrain_vlm
    from cloak_jax.train.step import init_state, make_optimizer
    from cloak_jax.train.vision import backbone_params, load_pretrained, save_vlm

    rs = np.random.default_rng(2)
    ts = [trials.make_trial(t, trials.DATA_SEED_BASE + 7, i) for i in range(2) for t in TASKS]
    colors, kinds = labels.vocab(ts)
    lab = {c: labels.scene_labels(ts, c, colors, kinds, list(TASKS)) for c in ("wrist", "exterior")}
    assert lab["wrist"]["has_container"].sum() == 6  # every task but fold names a container
    imgs = {c: rs.integers(0, 256, (len(ts), 224, 224, 3), dtype=np.uint8) for c in ("wrist", "exterior")}
    mc = get_config("debug")
    prompts = [t["prompt"] for t in ts]
    model, hist = pretrain_vlm(mc, imgs, prompts, lab, {c: v[:4] for c, v in imgs.items()}, prompts[:4],
                               {c: {k: v[:4] for k, v in d.items()} for c, d in lab.items()}, steps=4, batch_size=4,
                               evals=2, progress=False)
    assert [h["step"] for h in hist] == [2, 4] and all(np.isfinite(h["loss"]) for h in hist)
    fresh = mc.create(jax.random.key(0))  # pretrain_vlm's own init (seed 0)

    def flat(m):
        return {"/".join(map(str, k)): np.asarray(v.get_value()) for k, v in nnx.to_flat_state(nnx.state(m, nnx.Param))}

    before, after = flat(fresh), flat(model)
    moved = {k for k in after if not np.array_equal(after[k], before[k])}
    assert any(k.startswith("img/") for k in moved) and any(k.startswith("llm/layers0") for k in moved)
    assert not any(k.startswith(("llm/layers1", "llm/final_norm1", "action_", "time_")) for k in moved), sorted(moved)[:5]

    path = save_vlm(model, tmp_path / "vlm.npz", {"model": "debug"})
    config = TrainConfig(variant="cloak", model="debug", init_vision=str(path), seed=5)
    graphdef, state = init_state(config, config.model_config(), make_optimizer(config))
    run = flat(nnx.merge(graphdef, state.params))
    g2, s2 = init_state(TrainConfig(variant="cloak", model="debug", seed=5), config.model_config(), make_optimizer(config))
    plain = flat(nnx.merge(g2, s2.params))
    ours = {"img/" + k for k in flat(model.img)} | {"llm/" + k for k in backbone_params(model.llm)}
    assert any(k.startswith("llm/embedding") for k in ours) and not any(k.startswith("llm/layers1") for k in ours)
    for k in run:
        np.testing.assert_array_equal(run[k], after[k] if k in ours else plain[k], err_msg=k)
    tiny = get_config("tiny").create(jax.random.key(0))
    tiny_before = flat(tiny)
    with pytest.raises(ValueError, match="does not fit this model's ViT"):
        load_pretrained(tiny, path)
    assert all(np.array_equal(v, tiny_before[k]) for k, v in flat(tiny).items())  # nothing written


def test_grounding_terms_pool_real_tokens_and_skip_missing_labels():
    """`pooled_prompt` is the mean over real tokens only (padding ignored); `ground_terms` leaves out the
    container's error where a scene has none and the patch terms where the object is out of view
    (analytic: a head whose outputs are fixed)."""
    import jax.numpy as jnp
    from flax import nnx

    from cloak_jax.train.grounding import GroundHead, ground_terms, pooled_prompt

    out = jnp.arange(2 * 3 * 2, dtype=jnp.float32).reshape(2, 3, 2)
    mask = jnp.array([[True, True, False], [True, False, False]])
    np.testing.assert_allclose(np.asarray(pooled_prompt(out, mask)), [[1.0, 2.0], [6.0, 7.0]])

    head = GroundHead(2, 4, rngs=nnx.Rngs(0))
    pooled = jnp.ones((2, 2))
    pred = np.asarray(head.xy(pooled))
    xy4 = jnp.asarray(pred + np.array([[1.0, 1.0, 2.0, 2.0], [1.0, 1.0, 9.0, 9.0]]))  # errors 1 / 2 / 9
    wrist_out = jnp.zeros((2, 4, 2))  # the look read-out is then uniform: log 4 per scene
    mse, ce = ground_terms(head, pooled, wrist_out, xy4, jnp.array([True, False]), jnp.array([1, -1]))
    assert float(mse) == pytest.approx((4 * 1.0 + 2 * 4.0) / 6, rel=1e-5)  # scene 1's container (81) left out
    lp = np.asarray(_np_log_softmax(np.asarray(head.patch(pooled))[0]))
    assert float(ce) == pytest.approx(-lp[1] + np.log(4), rel=1e-5)  # scene 2 (out of view) left out


def _np_log_softmax(x):
    x = np.asarray(x, np.float64)
    return x - x.max() - np.log(np.sum(np.exp(x - x.max())))
