"""openpi pi05 params -> our model: name mapping, shape checks, reports, orbax round trip.

The pi05 layout itself (51 leaves) is checked against the reference JSON in test_config.py; here
a tree with openpi's exact leaf names, built at the debug config's sizes (openpi's formulas),
stands in for the 3.4 B-param checkpoint.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from cloak_jax.model import get_config, load_openpi_params, openpi_param_shapes, restore_openpi_params
from cloak_jax.model.openpi_weights import OPENPI_TO_OURS, flatten_openpi_tree


def _nest(flat: dict) -> dict:
    out: dict = {}
    for path, v in flat.items():
        node = out
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def _random_openpi_tree(cfg, seed=0):
    rs = np.random.default_rng(seed)
    return {p: rs.standard_normal(s).astype(np.float32) for p, s in openpi_param_shapes(cfg).items()}


@pytest.fixture()
def model():
    return get_config("debug").create(jax.random.key(3))


def _ours(model):
    return {"/".join(map(str, p)): v.get_value() for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def test_mapping_is_a_bijection_onto_our_params(model):
    ours = _ours(model)
    theirs = openpi_param_shapes(model.config)
    assert set(OPENPI_TO_OURS) == set(theirs)
    assert sorted(OPENPI_TO_OURS.values()) == sorted(ours)  # every param of ours, exactly once
    for p, s in theirs.items():
        assert ours[OPENPI_TO_OURS[p]].shape == s, p


def test_load_copies_every_leaf_and_runs(model, debug):
    flat = _random_openpi_tree(model.config)
    report = load_openpi_params(model, {"params": _nest(flat)})
    assert report.ok and len(report.loaded) == 51, str(report)
    ours = _ours(model)
    for p, v in flat.items():
        np.testing.assert_array_equal(ours[OPENPI_TO_OURS[p]], v, err_msg=p)
    # Same graph as the session's debug model, so its jitted loss runs on the loaded state.
    loss = debug.loss(nnx.state(model), jax.random.key(0), model.config.fake_batch(2))
    assert np.isfinite(loss)


def test_trailing_value_keys_are_stripped(model):
    flat = _random_openpi_tree(model.config, seed=1)
    tree = _nest({f"{p}/value": v for p, v in flat.items()})
    assert set(flatten_openpi_tree({"params": tree})) == set(flat)
    assert load_openpi_params(model, tree).ok


def test_missing_extra_and_misshaped_leaves_are_reported(model):
    flat = _random_openpi_tree(model.config)
    before = _ours(model)
    bad = dict(flat)
    del bad["PaliGemma/llm/layers/mlp_1/linear"]
    bad["PaliGemma/llm/layers/attn/qkv_einsum/w"] = np.zeros((2, 3))
    bad["time_mlp_in/kernel"] = np.zeros((5, 5), np.float32)
    with pytest.raises(ValueError) as e:
        load_openpi_params(model, _nest(bad))
    msg = str(e.value)
    assert "MISSING  PaliGemma/llm/layers/mlp_1/linear" in msg
    assert "EXTRA    PaliGemma/llm/layers/attn/qkv_einsum/w" in msg
    assert "SHAPE    time_mlp_in/kernel: got (5, 5), expected (32, 32)" in msg
    after = _ours(model)
    assert all(np.array_equal(before[k], after[k]) for k in before)  # strict: nothing written
    report = load_openpi_params(model, _nest(bad), strict=False)
    assert not report.ok and len(report.loaded) == 49
    np.testing.assert_array_equal(_ours(model)["img/patch_kernel"], flat["PaliGemma/img/embedding/kernel"])


def test_orbax_round_trip(model, tmp_path):
    ocp = pytest.importorskip("orbax.checkpoint")
    flat = _random_openpi_tree(model.config, seed=2)
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(tmp_path / "params", {"params": _nest(flat)})
    restored = restore_openpi_params(str(tmp_path / "params"))
    assert load_openpi_params(model, restored).ok
    np.testing.assert_array_equal(_ours(model)["llm/layers1/kv"], flat["PaliGemma/llm/layers/attn/kv_einsum_1/w"])
