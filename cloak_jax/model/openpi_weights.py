"""Load an openpi pi0.5 `params` tree into `Pi05`, shape-checked leaf by leaf.

openpi's tree (reference/openpi_pi05_params.{md,json}, 51 leaves for pi05_droid) is
`State.to_pure_dict()` of its `Pi0`; on disk (orbax item `params`) it is wrapped as
{"params": tree}, and trees written by openpi's `save_state` carry a trailing "value" key per
leaf. Both wrappers are removed here. Our param layout was chosen equal to openpi's (stacked
layer axis first, same einsum layouts), so every leaf maps by NAME only: no transposes.

`openpi_param_shapes(config)` writes openpi's paths and shapes from a config's widths by
openpi's formulas (independently of our modules), so a test checks it against the JSON for pi05
and the loader can be exercised on a reduced-size tree with the same leaf names.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np
from flax import nnx

from cloak_jax.model.config import ModelConfig

_IMG, _LLM = "PaliGemma/img", "PaliGemma/llm"


def _openpi_to_ours() -> dict[str, str]:
    """openpi leaf path -> our nnx state path ('/'-joined)."""
    m: dict[str, str] = {
        f"{_IMG}/embedding/kernel": "img/patch_kernel",
        f"{_IMG}/embedding/bias": "img/patch_bias",
        f"{_IMG}/pos_embedding": "img/pos_embedding",
        f"{_IMG}/Transformer/encoder_norm/scale": "img/norm_scale",
        f"{_IMG}/Transformer/encoder_norm/bias": "img/norm_bias",
        f"{_IMG}/head/kernel": "img/head/kernel",
        f"{_IMG}/head/bias": "img/head/bias",
        f"{_LLM}/embedder/input_embedding": "llm/embedding",
        f"{_LLM}/final_norm/scale": "llm/final_norm",
        f"{_LLM}/final_norm_1/Dense_0/kernel": "llm/final_norm1_kernel",
        f"{_LLM}/final_norm_1/Dense_0/bias": "llm/final_norm1_bias",
    }
    blk = f"{_IMG}/Transformer/encoderblock"
    for i in (0, 1):
        for leaf in ("scale", "bias"):
            m[f"{blk}/LayerNorm_{i}/{leaf}"] = f"img/blocks/ln{i}_{leaf}"
        for leaf in ("kernel", "bias"):
            m[f"{blk}/MlpBlock_0/Dense_{i}/{leaf}"] = f"img/blocks/mlp{i}_{leaf}"
    for theirs, ours in (("query", "q"), ("key", "k"), ("value", "v"), ("out", "out")):
        for leaf in ("kernel", "bias"):
            m[f"{blk}/MultiHeadDotProductAttention_0/{theirs}/{leaf}"] = f"img/blocks/{ours}_{leaf}"
    lay = f"{_LLM}/layers"
    for sfx, ours in (("", "llm/layers0"), ("_1", "llm/layers1")):
        m[f"{lay}/attn/q_einsum{sfx}/w"] = f"{ours}/q"
        m[f"{lay}/attn/kv_einsum{sfx}/w"] = f"{ours}/kv"
        m[f"{lay}/attn/attn_vec_einsum{sfx}/w"] = f"{ours}/attn_out"
        m[f"{lay}/mlp{sfx}/gating_einsum"] = f"{ours}/gating"
        m[f"{lay}/mlp{sfx}/linear"] = f"{ours}/linear"
    m[f"{lay}/pre_attention_norm/scale"] = "llm/layers0/attn_norm"
    m[f"{lay}/pre_ffw_norm/scale"] = "llm/layers0/ffw_norm"
    for theirs, ours in (("pre_attention_norm_1", "attn_norm"), ("pre_ffw_norm_1", "ffw_norm")):
        m[f"{lay}/{theirs}/Dense_0/kernel"] = f"llm/layers1/{ours}_kernel"
        m[f"{lay}/{theirs}/Dense_0/bias"] = f"llm/layers1/{ours}_bias"
    for lin in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"):
        for leaf in ("kernel", "bias"):
            m[f"{lin}/{leaf}"] = f"{lin}/{leaf}"
    return m


OPENPI_TO_OURS = _openpi_to_ours()


def openpi_param_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """openpi's pi05 leaf paths and shapes for `cfg`'s sizes (openpi's formulas, not our modules)."""
    v, g, e = cfg.vit, cfg.llm, cfg.expert
    Lv, Dv, nv, hv, Fv, P = v.depth, v.width, v.num_heads, v.head_dim, v.mlp_dim, v.patch_size
    blk = f"{_IMG}/Transformer/encoderblock"
    s: dict[str, tuple[int, ...]] = {
        f"{_IMG}/embedding/kernel": (P, P, 3, Dv),
        f"{_IMG}/embedding/bias": (Dv,),
        f"{_IMG}/pos_embedding": (1, v.num_patches, Dv),
        f"{_IMG}/Transformer/encoder_norm/scale": (Dv,),
        f"{_IMG}/Transformer/encoder_norm/bias": (Dv,),
        f"{_IMG}/head/kernel": (Dv, g.width),
        f"{_IMG}/head/bias": (g.width,),
        f"{blk}/MlpBlock_0/Dense_0/kernel": (Lv, Dv, Fv),
        f"{blk}/MlpBlock_0/Dense_0/bias": (Lv, Fv),
        f"{blk}/MlpBlock_0/Dense_1/kernel": (Lv, Fv, Dv),
        f"{blk}/MlpBlock_0/Dense_1/bias": (Lv, Dv),
        f"{blk}/MultiHeadDotProductAttention_0/out/kernel": (Lv, nv, hv, Dv),
        f"{blk}/MultiHeadDotProductAttention_0/out/bias": (Lv, Dv),
    }
    for i in (0, 1):
        s[f"{blk}/LayerNorm_{i}/scale"] = s[f"{blk}/LayerNorm_{i}/bias"] = (Lv, Dv)
    for name in ("query", "key", "value"):
        s[f"{blk}/MultiHeadDotProductAttention_0/{name}/kernel"] = (Lv, Dv, nv, hv)
        s[f"{blk}/MultiHeadDotProductAttention_0/{name}/bias"] = (Lv, nv, hv)
    lay = f"{_LLM}/layers"
    s[f"{_LLM}/embedder/input_embedding"] = (cfg.vocab_size, g.width)
    s[f"{_LLM}/final_norm/scale"] = (g.width,)
    s[f"{_LLM}/final_norm_1/Dense_0/kernel"] = (e.width, 3 * e.width)
    s[f"{_LLM}/final_norm_1/Dense_0/bias"] = (3 * e.width,)
    for sfx, c in (("", g), ("_1", e)):
        L, D = c.depth, c.width
        s[f"{lay}/attn/q_einsum{sfx}/w"] = (L, c.num_heads, D, c.head_dim)
        s[f"{lay}/attn/kv_einsum{sfx}/w"] = (L, 2, c.num_kv_heads, D, c.head_dim)
        s[f"{lay}/attn/attn_vec_einsum{sfx}/w"] = (L, c.num_heads, c.head_dim, D)
        s[f"{lay}/mlp{sfx}/gating_einsum"] = (L, 2, D, c.mlp_dim)
        s[f"{lay}/mlp{sfx}/linear"] = (L, c.mlp_dim, D)
    s[f"{lay}/pre_attention_norm/scale"] = s[f"{lay}/pre_ffw_norm/scale"] = (g.depth, g.width)
    for norm in ("pre_attention_norm_1", "pre_ffw_norm_1"):
        s[f"{lay}/{norm}/Dense_0/kernel"] = (e.depth, e.width, 3 * e.width)
        s[f"{lay}/{norm}/Dense_0/bias"] = (e.depth, 3 * e.width)
    A, D1 = cfg.action_dim, e.width
    s["action_in_proj/kernel"], s["action_in_proj/bias"] = (A, D1), (D1,)
    s["action_out_proj/kernel"], s["action_out_proj/bias"] = (D1, A), (A,)
    for lin in ("time_mlp_in", "time_mlp_out"):
        s[f"{lin}/kernel"], s[f"{lin}/bias"] = (D1, D1), (D1,)
    return s


@dataclasses.dataclass
class LoadReport:
    """What a load matched. Paths are openpi's."""

    loaded: list[str]
    missing: list[str]  # expected by openpi's layout for this config, absent from the tree
    extra: list[str]  # in the tree, not part of pi05's layout (or not mappable)
    mismatched: list[tuple[str, tuple, tuple]]  # (path, got shape, expected shape)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.extra or self.mismatched)

    def __str__(self) -> str:
        lines = [f"openpi params: {len(self.loaded)} leaves loaded"]
        lines += [f"  MISSING  {p}" for p in self.missing]
        lines += [f"  EXTRA    {p}" for p in self.extra]
        lines += [f"  SHAPE    {p}: got {g}, expected {e}" for p, g, e in self.mismatched]
        return "\n".join(lines)


def flatten_openpi_tree(tree: Mapping) -> dict[str, np.ndarray]:
    """Nested dict -> {'a/b/c': array}, dropping a top {'params': ...} and trailing 'value' keys."""
    if set(tree) == {"params"}:
        tree = tree["params"]
    flat: dict[str, np.ndarray] = {}

    def rec(node, prefix):
        if isinstance(node, Mapping):
            if set(node) == {"value"} and not isinstance(node["value"], Mapping):
                flat[prefix] = node["value"]
                return
            for k, sub in node.items():
                rec(sub, f"{prefix}/{k}" if prefix else str(k))
        else:
            flat[prefix] = node

    rec(tree, "")
    return flat


def load_openpi_params(model: nnx.Module, params: Mapping, strict: bool = True) -> LoadReport:
    """Copy an openpi pi05 params tree into `model` (in place), leaf by leaf.

    strict=True: any missing, extra or mis-shaped leaf raises ValueError with the full report and
    nothing is written. strict=False: leaves that match are written, the rest only reported.
    Values are cast to float32 (our param dtype).
    """
    flat = flatten_openpi_tree(params)
    expected = openpi_param_shapes(model.config)
    state = nnx.state(model, nnx.Param)
    ours = {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(state)}
    report = LoadReport([], sorted(set(expected) - set(flat)), [], [])
    updates: dict[str, np.ndarray] = {}
    for path in sorted(flat):
        arr = flat[path]
        if path not in expected or path not in OPENPI_TO_OURS:
            report.extra.append(path)
            continue
        target = ours[OPENPI_TO_OURS[path]]
        want = tuple(target.get_value().shape)
        assert want == expected[path], (path, want, expected[path])  # our layout == openpi's
        if tuple(arr.shape) != want:
            report.mismatched.append((path, tuple(arr.shape), want))
            continue
        updates[OPENPI_TO_OURS[path]] = arr
        report.loaded.append(path)
    if strict and not report.ok:
        raise ValueError("openpi params do not match this model config:\n" + str(report))
    for path, arr in updates.items():
        ours[path].set_value(jnp.asarray(arr, jnp.float32))
    return report


def restore_openpi_params(params_dir: str, dtype=None) -> dict:
    """Read openpi's orbax `params` item (e.g. <ckpt>/params) to host numpy arrays (nested dict).

    dtype: cast on restore (e.g. np.float32); None keeps the stored dtype.
    """
    import jax
    import orbax.checkpoint as ocp

    with ocp.PyTreeCheckpointer() as ckptr:
        meta = ckptr.metadata(params_dir)
        item = getattr(meta, "item_metadata", meta)
        item = getattr(item, "tree", item)
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray, dtype=dtype), item)
        tree = ckptr.restore(params_dir, ocp.args.PyTreeRestore(item=item, restore_args=restore_args))
    return tree
