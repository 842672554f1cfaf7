"""Train configs: every named TOML loads, typos name the closest match, fingerprints."""

from __future__ import annotations

import dataclasses

import pytest

from cloak_jax.train import VARIANTS, TrainConfig, config_names, get_config
from cloak_jax.train.config import from_dict


def test_every_named_config_loads_and_each_variant_has_a_debug_config():
    names = config_names()
    assert names, "cloak_jax/train/configs/ has no TOML configs"
    for n in names:
        cfg = get_config(n)
        assert cfg.name == n and cfg.variant in VARIANTS
        cfg.model_config()  # the model name resolves
    for v in VARIANTS:
        assert get_config(f"debug_{v}").variant == v


def test_config_name_typo_suggests_the_closest():
    with pytest.raises(ValueError, match="did you mean 'debug_cloak'"):
        get_config("debug_clok")


def test_unknown_field_suggests_the_closest(tmp_path):
    with pytest.raises(ValueError, match="did you mean 'learning_rate'"):
        from_dict({"learnin_rate": 1e-3}, "x")
    with pytest.raises(ValueError, match="did you mean 'disk_radius_px'"):
        from_dict({"augment": {"disk_radius": [8, 16]}}, "x")
    with pytest.raises(ValueError, match="did you mean 'overlap'"):
        TrainConfig(variant="overlapp")
    p = tmp_path / "mine.toml"
    p.write_text('variant = "noaug"\nbatch_sise = 8\n')
    with pytest.raises(ValueError, match="batch_sise.*did you mean 'batch_size'"):
        get_config(str(p))


def test_toml_overrides_and_nested_augment(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('variant = "overlap"\noverlap_targets = ["franka_umi", "yam"]\n[augment]\nn_disks = [0, 3]\n')
    cfg = get_config(str(p))
    assert cfg.name == "mine" and cfg.overlap_targets == ("franka_umi", "yam")
    assert cfg.augment.n_disks == (0, 3) and cfg.augment.n_capsules == (1, 2)  # the rest: paper defaults


def test_fingerprint_ignores_run_length_and_io_only():
    a = get_config("debug_cloak")
    assert a.fingerprint() == a.replace(num_train_steps=7, checkpoint_dir="/x", resume=True, save_interval=3).fingerprint()
    for change in ({"learning_rate": 2e-3}, {"variant": "noaug"}, {"seed": 1}, {"name": "other"}):
        assert a.fingerprint() != a.replace(**change).fingerprint(), change


def test_bad_values_are_named():
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="resume and --overwrite"):
        TrainConfig(resume=True, overwrite=True)
    with pytest.raises(ValueError, match="compute_dtype"):
        TrainConfig(compute_dtype="fp16")
    for h in (0, 17):
        with pytest.raises(ValueError, match="action_horizon must be in 1 .. 16"):
            TrainConfig(action_horizon=h)
    with pytest.raises(ValueError, match="paligemma_tokenizer.model"):  # openpi weights + byte ids
        TrainConfig(model="pi05", init_weights="checkpoints/pi05_base/params")
    from cloak_jax.train.loop import make_data

    with pytest.raises(ValueError, match="toy source .* need a dataset"):  # the toy source has byte ids only
        cfg = TrainConfig(tokenizer="paligemma_tokenizer.model")
        make_data(cfg, cfg.model_config())
    for name in ("droid_cloak", "droid_noaug", "droid_overlap", "droid_nomask"):  # the paper's recipe sets it
        assert get_config(name).tokenizer.endswith("paligemma_tokenizer.model"), name
    assert dataclasses.is_dataclass(TrainConfig)


def test_a_run_written_before_a_field_existed_resumes_with_that_runs_value(tmp_path):
    import json

    from cloak_jax.train.checkpoint import RUN_FILE, CheckpointDirError, prepare_dir

    cfg = get_config("debug_cloak").replace(checkpoint_dir=str(tmp_path / "run"))
    prepare_dir(cfg)
    run = json.loads((tmp_path / "run" / RUN_FILE).read_text())
    for k in ("tokenizer", "image_augment", "norm_stats"):
        del run["fingerprint"][k]  # as an older version wrote it
    (tmp_path / "run" / RUN_FILE).write_text(json.dumps(run))
    # that run used byte ids and no image augmentation: resuming it needs the same
    with pytest.raises(CheckpointDirError, match="image_augment: False -> True"):
        prepare_dir(cfg)
    prepare_dir(cfg.replace(image_augment=False))
    with pytest.raises(CheckpointDirError, match="tokenizer: 'byte' -> 'other.model'"):
        prepare_dir(cfg.replace(image_augment=False, tokenizer="other.model"))


def test_action_horizon_override_reaches_the_model_and_the_deployed_run(tmp_path):
    """The override changes the trained model's H, and a run's RunSpec (deployment) builds the
    same model; a run.json written before the field existed reads as no override."""
    import json

    from cloak_jax import runs
    from cloak_jax.train.checkpoint import RUN_FILE, prepare_dir

    cfg = get_config("sim_cloak").replace(action_horizon=4, checkpoint_dir=str(tmp_path / "run"))
    assert cfg.model_config().action_horizon == 4 and get_config("sim_cloak").model_config().action_horizon == 16
    prepare_dir(cfg)
    assert runs.read_run(tmp_path / "run").model_config() == cfg.model_config()
    run = json.loads((tmp_path / "run" / RUN_FILE).read_text())
    del run["fingerprint"]["action_horizon"]  # as an older version wrote it
    (tmp_path / "run" / RUN_FILE).write_text(json.dumps(run))
    assert runs.read_run(tmp_path / "run").model_config().action_horizon == 16


def test_train_cli_typo_names_the_closest_config():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[2] / "experiments" / "train.py"
    spec = importlib.util.spec_from_file_location("train_cli", path)
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    assert cli.split_config_arg(["--num-train-steps", "3", "--config=debug_noaug"]) == ("debug_noaug", ["--num-train-steps", "3"])
    with pytest.raises(SystemExit, match="did you mean 'debug_overlap'"):
        cli.main(["--config", "debug_overlpa"])
    with pytest.raises(SystemExit, match="usage"):
        cli.main(["--num-train-steps", "3"])


def test_weight_decay_spares_biases_and_norm_scales():
    """AdamW decays weight matrices and embeddings only, also in stacked layers (where every
    per-layer bias and norm scale has a leading layer axis): one optimizer step on zero
    gradients moves exactly the decayed parameters."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from flax import nnx

    from cloak_jax.train import make_optimizer
    from cloak_jax.train.step import decays

    cfg = dataclasses.replace(get_config("debug_cloak"), weight_decay=0.1, warmup_steps=0)
    params = nnx.state(cfg.model_config().create(jax.random.key(0)), nnx.Param)
    params = jax.tree.map(lambda x: x + 1.0, params)  # nonzero everywhere (zero-init gates too)
    tx = make_optimizer(cfg)
    upd, _ = tx.update(jax.tree.map(jnp.zeros_like, params), tx.init(params), params)
    moved = {jax.tree_util.keystr(p): bool(jnp.any(u != 0)) for p, u in jax.tree_util.tree_flatten_with_path(upd)[0]}
    for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]:
        name = jax.tree_util.keystr(path)
        assert moved[name] == decays(path), name
    names = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0] if decays(p)]
    assert any("q_kernel" in n for n in names) and any("embedding" in n for n in names)
    assert not any(n.endswith(("bias'].value", "scale'].value", "norm'].value")) for n in names)
    assert any("ln0_scale" in jax.tree_util.keystr(p) and jnp.ndim(x) >= 2
               for p, x in jax.tree_util.tree_flatten_with_path(params)[0])  # stacked: 2-D, still spared
