"""Reading a training run's directory: what its run.json says (`RunSpec`) and its checkpoints' params.

Training (`cloak_jax.train`) writes the directory; deployment (`cloak_jax.policy`) and training
itself (resume, `train.load_checkpoint`) read it here, so neither side needs the other. Layout:

  <dir>/run.json          {"config": name, "model": model config name, "fingerprint": every
                          TrainConfig field that shapes the trajectory (`TrainConfig.fingerprint`)}
  <dir>/<step>/state      the TrainState (params, optimizer state, EMA or None, step, train key)
  <dir>/<step>/data       the training iterator's state (JSON)
  <dir>/<step>/extra      JSON kept with the checkpoint (e.g. "norm_stats", openpi's format)

`RunSpec` is the part of a run's config that deployment reads; `read_run(dir)` fills it from
run.json without the training package (whose `run_config` builds the full TrainConfig from the
same fields, `run_fields`). `load_checkpoint(run)` restores only the params (or their EMA) of a
checkpoint: the optimizer state is never read, so it needs no optimizer.

Evaluation weights (`export_weights(run, out)`): a run dir that holds only what deployment
reads, small enough to move or commit: run.json, and under weights/ the params (EMA by
default) of one step as .npz shards of at most `max_file_bytes` each (bf16 by default: 2 bytes
a parameter), plus index.json (step, which params, dtype, shards, the checkpoint's extra JSON).
`load_checkpoint` reads such a dir like a training run's (the params cast back to the model's
dtypes), so `Policy.load(out, ...)` and `experiments/evaluate.py --run out` take it as is.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import jax

RUN_FILE = "run.json"
WEIGHTS_DIR, WEIGHTS_INDEX = "weights", "index.json"  # exported evaluation weights (export_weights)
CHECKPOINT_ITEMS = ("state", "data", "extra")  # the items of a <dir>/<step> checkpoint

# Fields added to TrainConfig after runs were written, with the value those runs implicitly had
# (a run.json without the field ran so; resuming it needs the same value, not the new default).
ADDED_FIELDS: dict[str, Any] = {"tokenizer": "byte", "image_augment": False, "norm_stats": None, "state_dropout": 0.0,
                                 "action_horizon": None, "delta_actions": False, "vit_posemb": None,
                                 "init_vision": None, "vision_lr_scale": 1.0}


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What deployment reads of a training run's config (the same-named `TrainConfig` fields)."""

    name: str  # the config's name
    variant: str  # cloak | noaug | overlap | nomask
    model: str  # cloak_jax.model config name: debug | tiny | small | pi05
    compute_dtype: str | None  # the model's compute dtype override (None: the model's)
    remat: bool | None  # the model's remat override
    max_token_len: int | None  # the model's prompt token budget override
    tokenizer: str  # "byte" or a SentencePiece .model path
    source_embodiment: str  # cloak_jax.robots name of the robot the data shows
    wrist_src_hw: tuple[int, int]  # wrist frame size before letterboxing, px
    mask_dilate_px: int  # dilation of rendered masks, px of the letterboxed frame
    checkpoint_dir: str  # the run's directory
    action_horizon: int | None = None  # the model's chunk length override
    state_dropout: float = 0.0  # share of training prompts without the state (Policy(state_tokens=False) needs > 0)
    delta_actions: bool = False  # the model's arm actions are relative to the source state (Policy adds it back)
    vit_posemb: str | None = None  # the ViT's position embeddings override (None: the model's)

    @classmethod
    def of(cls, config) -> RunSpec:
        """The spec of any config with these fields (a `TrainConfig`, or a RunSpec)."""
        if isinstance(config, RunSpec):
            return config
        missing = [f.name for f in dataclasses.fields(cls) if not hasattr(config, f.name)]
        if missing:
            raise TypeError(f"{type(config).__name__} lacks {missing}: pass a run's TrainConfig or a "
                            "cloak_jax.runs.RunSpec (read_run(run_dir))")
        return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(cls)})

    def __post_init__(self):
        object.__setattr__(self, "wrist_src_hw", tuple(int(x) for x in self.wrist_src_hw))

    def model_config(self):
        """The `cloak_jax.model.ModelConfig` the run trained (`model_config`)."""
        return model_config(self)


MODEL_OVERRIDES = ("compute_dtype", "remat", "max_token_len", "action_horizon")  # run fields that replace the model's


def model_config(config):
    """The `cloak_jax.model.ModelConfig` named by `config.model`, with its compute_dtype / remat /
    max_token_len / action_horizon / vit_posemb overrides (those that are not None)."""
    from cloak_jax.model import get_config as get_model_config

    cfg = get_model_config(config.model)
    over = {k: getattr(config, k) for k in MODEL_OVERRIDES if getattr(config, k) is not None}
    if getattr(config, "vit_posemb", None) is not None:
        over["vit"] = dataclasses.replace(cfg.vit, posemb=config.vit_posemb)
    return cfg.replace(**over) if over else cfg


def run_fields(path: str | Path) -> tuple[str, dict[str, Any], Path]:
    """(config name, the run's fingerprint fields with `ADDED_FIELDS` filled in, run.json's path)."""
    path = Path(path).resolve()
    run_file = path / RUN_FILE
    if not run_file.is_file():
        raise FileNotFoundError(f"{path} is not a training run's checkpoint dir ({RUN_FILE} missing); pass the "
                                "--checkpoint-dir of experiments/train.py (default out/train/<config>)")
    run = json.loads(run_file.read_text())
    fp = {**ADDED_FIELDS, **run.get("fingerprint", {})}
    name = fp.pop("name", run.get("config", "custom"))
    return name, fp, run_file


def read_run(path: str | Path) -> RunSpec:
    """The `RunSpec` of the run in `path` (its run.json), pointing at that dir."""
    name, fp, run_file = run_fields(path)
    want = [f.name for f in dataclasses.fields(RunSpec) if f.name not in ("name", "checkpoint_dir")]
    missing = [k for k in want if k not in fp]
    if missing:
        raise ValueError(f"{run_file} lacks {missing} in its fingerprint: not a run.json of cloak_jax's training "
                         "(experiments/train.py writes one per --checkpoint-dir)")
    return RunSpec(name=name, checkpoint_dir=str(run_file.parent), **{k: fp[k] for k in want})


def _manager(path: Path):
    import orbax.checkpoint as ocp

    # save_interval_steps=0 and a handler for every item: orbax logs a warning otherwise (read-only
    # managers reset the interval; an item found without a handler), which a newcomer reads as trouble.
    # It also logs "Given directory is read only" for every read-only manager: that one message
    # (and only it) is dropped while the manager is built.
    options = ocp.CheckpointManagerOptions(create=False, read_only=True, save_interval_steps=0)
    handlers = {"state": ocp.PyTreeCheckpointHandler(), "data": ocp.JsonCheckpointHandler(),
                "extra": ocp.JsonCheckpointHandler()}
    quiet = _DropMessage(_READ_ONLY_MESSAGE)
    logger = logging.getLogger("absl")
    logger.addFilter(quiet)
    try:
        return ocp.CheckpointManager(path, options=options, item_names=CHECKPOINT_ITEMS, item_handlers=handlers)
    finally:
        logger.removeFilter(quiet)


_READ_ONLY_MESSAGE = "Given directory is read only=%s"  # orbax's format string (checkpoint_manager.py)


class _DropMessage(logging.Filter):
    """Drops the log records made from exactly one format string."""

    def __init__(self, msg: str):
        super().__init__()
        self.msg = msg

    def filter(self, record: logging.LogRecord) -> bool:
        return record.msg != self.msg


def load_checkpoint(run: RunSpec | str | Path, step: int | None = None, ema: bool = True):
    """(graphdef, params, extra, step) of a checkpoint of `run` (a RunSpec, a TrainConfig, or a run
    dir): the latest step by default, the EMA params if the run kept them and `ema`; extra: the
    JSON kept with it (norm stats, ...). Only those params are read (orbax partial restore)."""
    import orbax.checkpoint as ocp
    from flax import nnx

    from cloak_jax.model import Pi05

    spec = read_run(run) if isinstance(run, (str, Path)) else RunSpec.of(run)
    path = Path(spec.checkpoint_dir).resolve()
    if not path.is_dir():
        raise FileNotFoundError(f"no checkpoint in {path} (no such directory)")
    mc = spec.model_config()
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: Pi05(mc, rngs=nnx.Rngs(params=jax.random.key(0)))),
                                   nnx.Param)
    if (path / WEIGHTS_DIR / WEIGHTS_INDEX).is_file() and not _has_steps(path):
        params, extra, saved_step = _read_weights(path / WEIGHTS_DIR, abstract, ema)
        if step is not None and int(step) != saved_step:
            raise FileNotFoundError(f"{path} holds exported weights of step {saved_step} only, not step {step}")
        return graphdef, params, extra, saved_step
    manager = _manager(path)
    try:
        step = manager.latest_step() if step is None else int(step)
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {path}")
        if step not in manager.all_steps():
            raise FileNotFoundError(f"no checkpoint of step {step} in {path}; it holds steps {manager.all_steps()}")
        saved = manager.item_metadata(step)["state"]
        which = "ema" if ema and saved.get("ema") is not None else "params"
        sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        item = {which: jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding), abstract)}
        out = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.PyTreeRestore(item=item, partial_restore=True,
                                         restore_args=jax.tree.map(lambda a: ocp.ArrayRestoreArgs(sharding=sharding),
                                                                   item)),
            extra=ocp.args.JsonRestore()))
    finally:
        manager.close()
    return graphdef, out["state"][which], out["extra"], int(step)


def _has_steps(path: Path) -> bool:
    return any(p.is_dir() and p.name.isdigit() for p in path.iterdir())


def _flat(tree) -> dict[str, Any]:
    return {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def export_weights(run: RunSpec | str | Path, out: str | Path, step: int | None = None, ema: bool = True,
                   dtype: str = "bfloat16", max_file_bytes: int = 15 * 2**20) -> Path:
    """Write `run`'s evaluation weights to `out` (module docstring); returns `out`.

    dtype: "bfloat16" or "float32" (what the shards store; loading casts back to the model's
    dtypes). max_file_bytes: the largest shard (a single bigger array gets a shard of its own).
    """
    import jax.numpy as jnp
    import numpy as np

    if dtype not in ("bfloat16", "float32"):
        raise ValueError(f"dtype must be 'bfloat16' or 'float32', got {dtype!r}")
    spec = read_run(run) if isinstance(run, (str, Path)) else RunSpec.of(run)
    out = Path(out)
    if out.resolve() == Path(spec.checkpoint_dir).resolve():
        raise ValueError(f"export to another folder than the run itself ({out})")
    _, params, extra, step = load_checkpoint(spec, step, ema)
    flat = {k: np.asarray(jax.device_get(v)) for k, v in _flat(params).items()}
    store = {k: (v.astype(jnp.bfloat16).view(np.uint16) if dtype == "bfloat16" and v.dtype.kind == "f" else v)
             for k, v in flat.items()}
    shards: list[dict] = [{}]
    size = 0
    for k, v in store.items():
        if shards[-1] and size + v.nbytes > max_file_bytes:
            shards.append({})
            size = 0
        shards[-1][k] = v
        size += v.nbytes
    wdir = out / WEIGHTS_DIR
    wdir.mkdir(parents=True, exist_ok=True)
    for old in wdir.glob("params-*.npz"):
        old.unlink()
    names = []
    for i, shard in enumerate(shards):
        names.append(f"params-{i:03d}-of-{len(shards):03d}.npz")
        np.savez(wdir / names[-1], **{f"a{j}": v for j, v in enumerate(shard.values())})
    keys = [list(shard) for shard in shards]
    dtypes = {k: str(v.dtype) for k, v in flat.items()}
    index = {"step": step, "params": "ema" if ema else "params", "dtype": dtype, "shards": names, "keys": keys,
             "dtypes": dtypes, "extra": extra, "source": str(Path(spec.checkpoint_dir).resolve())}
    (wdir / WEIGHTS_INDEX).write_text(json.dumps(index))
    run_json = json.loads((Path(spec.checkpoint_dir) / RUN_FILE).read_text())
    (out / RUN_FILE).write_text(json.dumps(run_json, indent=1, sort_keys=True))
    return out


def _read_weights(wdir: Path, abstract, ema: bool):
    import jax.numpy as jnp
    import numpy as np

    index = json.loads((wdir / WEIGHTS_INDEX).read_text())
    if not ema and index["params"] == "ema":
        raise ValueError(f"{wdir} holds the EMA params only (exported with ema=True); load with ema=True")
    values: dict[str, Any] = {}
    for name, keys in zip(index["shards"], index["keys"]):
        with np.load(wdir / name) as z:
            for j, k in enumerate(keys):
                values[k] = z[f"a{j}"]
    want = _flat(abstract)
    missing, extra_keys = sorted(set(want) - set(values)), sorted(set(values) - set(want))
    if missing or extra_keys:
        raise ValueError(f"{wdir} does not match the run's model: missing {missing[:3]}, unexpected {extra_keys[:3]} "
                         f"(exported from another model config?)")
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    leaves = []
    for k, a in want.items():
        v = values[k]
        if index["dtype"] == "bfloat16" and v.dtype == np.uint16 and index["dtypes"][k] != "uint16":
            v = v.view(jnp.bfloat16)
        if tuple(v.shape) != tuple(a.shape):
            raise ValueError(f"{wdir}: {k} has shape {v.shape}, the model wants {a.shape}")
        leaves.append(jax.device_put(v.astype(a.dtype), sharding))
    params = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(abstract), leaves)
    return params, index["extra"], int(index["step"])


__all__ = ["ADDED_FIELDS", "CHECKPOINT_ITEMS", "RUN_FILE", "RunSpec", "WEIGHTS_DIR", "export_weights", "load_checkpoint",
           "model_config", "read_run", "run_fields"]
