"""Building a `Policy` from a training run's directory: its run.json, checkpoint and normalization.

    policy = cloak_jax.policy.load("out/train/debug_cloak", "franka_umi", T_ee_cam=T)   # = Policy.load

The run directory is read through `cloak_jax.runs` (run.json -> `RunSpec`; a checkpoint's params,
EMA if the run kept them, and the JSON kept with it); the normalization statistics are the ones
the run trained with, kept in the checkpoint. Everything else (masks, model, retargeting) is the
runtime `Policy`'s.
"""

from __future__ import annotations

from pathlib import Path

from cloak_jax import runs
from cloak_jax.data import normalization as nrm
from cloak_jax.policy.runtime import Policy
from cloak_jax.robots import Embodiment


def load(run_dir: str | Path, target: Embodiment | str, *, step: int | None = None, ema: bool = True,
         **kwargs) -> Policy:
    """The run in `run_dir` (a `--checkpoint-dir` of experiments/train.py) on `target`, from its
    latest checkpoint (or `step`), EMA params if the run kept them and `ema`; kwargs: `Policy(...)`
    (T_ee_cam, K, T_src_trg, num_steps, seed, tokenizer, retarget_options, max_chunk_tip_err, pad_batch,
    state_tokens)."""
    spec = runs.read_run(run_dir)
    graphdef, params, extra, _ = runs.load_checkpoint(spec, step, ema)
    if "norm_stats" not in extra:
        raise ValueError(f"the checkpoint in {run_dir} keeps no normalization statistics (written before they "
                         "were kept with checkpoints); pass them: spec = cloak_jax.runs.read_run(run_dir); "
                         "graphdef, params, _, _ = cloak_jax.runs.load_checkpoint(spec); Policy(spec, graphdef, "
                         "params, stats, target) with stats = cloak_jax.data.load_norm_stats(the dataset's "
                         "norm_stats.json), or the toy source's toy_norm_stats() for a toy run")
    stats = nrm.stats_from_json(extra["norm_stats"], f"{run_dir} checkpoint norm_stats")
    return Policy(spec, graphdef, params, stats, target, **kwargs)


__all__ = ["load"]
