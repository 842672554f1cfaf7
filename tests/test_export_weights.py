"""Exported evaluation weights (cloak_jax.runs.export_weights): a small run dir that loads like the run."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloak_jax import runs
from cloak_jax.data import stats_to_json
from cloak_jax.train import get_config, init_state, make_optimizer
from cloak_jax.train.checkpoint import Checkpointer, prepare_dir
from cloak_jax.train.source import toy_norm_stats


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A debug_cloak checkpoint at step 3 with EMA params that differ from the params."""
    path = tmp_path_factory.mktemp("run")
    config = get_config("debug_cloak").replace(dataset_dir=None, make_fixture=False, max_token_len=96,
                                               checkpoint_dir=str(path), ema_decay=0.99)
    prepare_dir(config)
    _, state = init_state(config, config.model_config(), make_optimizer(config))
    rs = np.random.default_rng(3)
    nudge = lambda p: p + jnp.asarray(0.05 * rs.standard_normal(p.shape), p.dtype)  # noqa: E731
    state = state.replace(params=jax.tree.map(nudge, state.params), ema=jax.tree.map(nudge, state.ema))
    ckpt = Checkpointer(path, 1)
    ckpt.save(3, state, {}, {"norm_stats": stats_to_json(toy_norm_stats())})
    ckpt.close()
    return path


def _leaves(params):
    return [np.asarray(x) for x in jax.tree.leaves(params)]


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_exported_weights_load_like_the_run(run_dir, tmp_path, dtype):
    _, ref, extra, step = runs.load_checkpoint(run_dir)  # the EMA params
    out = runs.export_weights(run_dir, tmp_path / "eval", dtype=dtype, max_file_bytes=64 * 1024)
    index = json.loads((out / runs.WEIGHTS_DIR / "index.json").read_text())
    files = sorted((out / runs.WEIGHTS_DIR).glob("params-*.npz"))
    assert len(files) == len(index["shards"]) > 1 and index["step"] == 3 and index["params"] == "ema"
    assert (out / runs.RUN_FILE).is_file() and runs.read_run(out).variant == "cloak"
    _, got, extra2, step2 = runs.load_checkpoint(out)
    assert step2 == step and extra2 == extra
    assert jax.tree.structure(got) == jax.tree.structure(ref)
    for a, b in zip(_leaves(got), _leaves(ref)):
        assert a.dtype == b.dtype and a.shape == b.shape
        if dtype == "float32":
            np.testing.assert_array_equal(a, b)
        else:  # bf16 rounding of each value, nothing else
            np.testing.assert_array_equal(a, b.astype(jnp.bfloat16).astype(b.dtype))
    if dtype == "bfloat16":
        size = sum(f.stat().st_size for f in files)
        n = sum(x.size for x in _leaves(ref))
        assert size < 2.2 * n + 64 * 1024 * len(files)  # ~2 bytes a parameter


def test_export_refuses_what_it_cannot_do(run_dir, tmp_path):
    with pytest.raises(ValueError, match="dtype must be"):
        runs.export_weights(run_dir, tmp_path / "x", dtype="float16")
    with pytest.raises(ValueError, match="another folder"):
        runs.export_weights(run_dir, run_dir)
    out = runs.export_weights(run_dir, tmp_path / "eval")
    with pytest.raises(FileNotFoundError, match="step 3 only"):
        runs.load_checkpoint(out, step=5)
    with pytest.raises(ValueError, match="EMA params only"):
        runs.load_checkpoint(out, ema=False)


def test_loading_a_checkpoint_logs_no_warning(run_dir, caplog):
    """orbax's read-only manager warns on every load unless told otherwise (a newcomer reads it as trouble)."""
    import logging

    with caplog.at_level(logging.WARNING):
        runs.load_checkpoint(run_dir)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], [r.getMessage() for r in caplog.records]
