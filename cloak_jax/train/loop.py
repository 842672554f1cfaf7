"""The training loop: data -> jitted step -> metrics, validation, checkpoints.

`train(config)` runs `config.num_train_steps` steps (resuming from the latest checkpoint with
`config.resume`) and returns the metrics rows it wrote. Outputs in `config.checkpoint_dir`:
checkpoints (`checkpoint.py`), `metrics.jsonl` (one row per logged step: {"step", "loss",
"grad_norm", "lr", "mask_frac"} plus {"val_loss", "val_action_mse"} at validation steps;
"step" counts updates done, 0 = before training). The loss curve (`loss.png`) is drawn by
`cloak_jax.figures.loss` from the rows `train` returns (experiments/train.py does).

Exact resume: the step's keys depend only on the step number, the iterator state is restored
with the train state, and rows of `metrics.jsonl` past the restored step (written by a killed
run after its last save) are dropped, so an interrupted run's curve and final parameters equal
an uninterrupted one's.

Stopping early: SIGTERM (what `timeout`, SLURM and most schedulers send before a kill) ends the
loop after the step in flight: that step is logged and checkpointed, and `train` returns as if
`num_train_steps` had been that step (`--resume` continues from it). Only in the main thread.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import jax
import numpy as np

from cloak_jax import runs
from cloak_jax.train import sharding
from cloak_jax.train.checkpoint import Checkpointer, prepare_dir
from cloak_jax.train.config import TrainConfig
from cloak_jax.train.masks import MaskPipeline
from cloak_jax.train.step import (STEP_KEYS, abstract_state, check_batch, init_state, make_eval_step,
                                  make_optimizer, make_train_step, rng_streams)

METRICS_FILE = "metrics.jsonl"


@dataclasses.dataclass
class Data:
    """What the loop needs from a data source.

    train: iterator of batches with grain's `get_state()` / `set_state(dict)`.
    val: the fixed validation batches (evaluated with the same keys every time).
    extra: JSON kept with every checkpoint (e.g. normalization statistics).
    """

    train: Iterator[dict]
    val: list[dict]
    extra: dict = dataclasses.field(default_factory=dict)


def make_data(config: TrainConfig, model_config) -> Data:
    """The config's data: the toy in-memory source (dataset_dir None) or `cloak_jax.data`."""
    if config.dataset_dir is None:
        from cloak_jax.data.normalization import stats_to_json
        from cloak_jax.train.source import ArrayIterator, toy_frames, toy_norm_stats

        if config.tokenizer != "byte" or config.norm_stats:
            raise ValueError("the toy source (dataset_dir = None) tokenizes bytes and normalizes by its own "
                             f"statistics; tokenizer = {config.tokenizer!r} / norm_stats = {config.norm_stats!r} "
                             "need a dataset: set dataset_dir")
        if config.state_dropout:
            raise ValueError(f"state_dropout = {config.state_dropout} needs a dataset (cloak_jax.data's loader "
                             "drops the state tokens); the toy source (dataset_dir = None) has none: set dataset_dir")
        if config.delta_actions:
            raise ValueError("delta_actions needs a dataset (cloak_jax.data's loader makes the deltas and their "
                             "statistics); the toy source (dataset_dir = None) has none: set dataset_dir")

        n_val = max(1, config.toy_episodes // 4)  # the last episodes are held out
        frames = toy_frames(config.toy_episodes + n_val, config.toy_frames, max_token_len=model_config.max_token_len,
                            src_hw=config.wrist_src_hw, embodiment=config.source_embodiment, seed=config.seed,
                            paint_gripper=config.variant != "nomask")
        is_val = frames["episode_index"] >= config.toy_episodes
        train = {k: v[~is_val] for k, v in frames.items()}
        val = ArrayIterator({k: v[is_val] for k, v in frames.items()}, config.batch_size, shuffle=False)
        return Data(ArrayIterator(train, config.batch_size, seed=config.seed),
                    [next(val) for _ in range(config.num_val_batches)],
                    extra={"norm_stats": stats_to_json(toy_norm_stats(config.source_embodiment))})
    return _loader_data(config, model_config)


def data_config(config: TrainConfig, model_config=None):
    """The `cloak_jax.data.DataConfig` a run of `config` reads its dataset with (split, seed,
    batch size, tokenizer, statistics): build the same one to look at or prepare that data
    (the quickstart's data stage does, so its split is the train stage's)."""
    from cloak_jax import data as cdata

    if config.dataset_dir is None:
        raise ValueError(f"{config.name}: dataset_dir is None (the toy in-memory source): no DataConfig to build")
    model_config = config.model_config() if model_config is None else model_config
    return cdata.DataConfig(root=str(config.dataset_dir), calibration_table=config.calibration_table,
                            batch_size=config.batch_size, seed=config.seed, max_token_len=model_config.max_token_len,
                            val_fraction=config.val_fraction, read_threads=config.data_read_threads,
                            worker_count=config.data_workers, tokenizer=config.tokenizer, norm_stats=config.norm_stats,
                            frame_cache=config.frame_cache, state_dropout=config.state_dropout,
                            delta_actions=config.delta_actions)


def _loader_data(config: TrainConfig, model_config) -> Data:
    """`cloak_jax.data`'s grain loader over `config.dataset_dir` (the fixture made on demand)."""
    from cloak_jax import data as cdata
    from cloak_jax.data import pipeline, synthetic

    root = Path(config.dataset_dir)
    made = config.make_fixture and not (root / "meta" / "info.json").is_file()
    if made:
        synthetic.fixture(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"no dataset at {root} (meta/info.json missing): generate one with "
                                "experiments/make_dataset.py, or set make_fixture = true for the small fixture")
    dc = data_config(config, model_config)
    vocab = pipeline.make_tokenizer(dc).text.vocab_size
    if vocab > model_config.vocab_size:
        raise ValueError(f"tokenizer {config.tokenizer!r} has {vocab} ids but model {config.model!r} embeds only "
                         f"{model_config.vocab_size}: use the tokenizer the model was made for (pi05: PaliGemma's, "
                         f"257,152; debug / tiny / small: 'byte')")
    episodes = cdata.open_episodes(dc)
    wrist = episodes.meta.info["features"][episodes.layout.wrist]
    hw = tuple(int(x) for x in wrist.get("shape", [])[:2])
    if hw and hw != tuple(config.wrist_src_hw):  # the masks' geometry comes from wrist_src_hw
        raise ValueError(f"{root}: the wrist video {episodes.layout.wrist!r} is {hw[0]} x {hw[1]} but the config's "
                         f"wrist_src_hw is {tuple(config.wrist_src_hw)}: the rendered masks would not line up; "
                         f"set wrist_src_hw = {list(hw)} (and the intrinsics for that size)")
    if jax.process_index() == 0:  # one writer; the others wait for it
        done = pipeline.ensure_norm_stats(dc, episodes)
        if done and made:  # the fixture's own statistics are for its default split, not this config's
            print(f"made the synthetic fixture at {root}; its norm stats are over this config's train split "
                  f"({len(episodes.episodes('train'))} episodes, val_fraction {dc.val_fraction})", flush=True)
        elif done:
            print(done, flush=True)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("cloak_jax norm stats")
    train = iter(cdata.make_loader(dc, "train", episodes=episodes))
    val: list[dict] = []
    if config.num_val_batches and episodes.num_frames("val") >= config.batch_size:
        it = iter(cdata.make_loader(dc, "val", episodes=episodes))
        for _ in range(config.num_val_batches):
            try:
                val.append(next(it))
            except StopIteration:
                break
    stats = json.loads(pipeline.norm_stats_path(dc).read_text())
    return Data(train, val, extra={"norm_stats": stats, "report": episodes.report.summary()})


def _read_rows(path: Path, upto: int) -> list[dict]:
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["step"] <= upto]


def _write_rows(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def train(config: TrainConfig, data: Data | None = None, devices=None) -> list[dict]:
    """Run (or resume) training; return every metrics row of the run so far (see module doc)."""
    model_config = config.model_config()
    path = prepare_dir(config)
    ckpt = Checkpointer(path, config.keep_checkpoints)
    mesh = sharding.make_mesh(config.fsdp, devices)
    if config.batch_size % mesh.devices.size:
        raise ValueError(f"batch_size {config.batch_size} must be a multiple of the {mesh.devices.size} devices")
    tx = make_optimizer(config)
    graphdef, abstract = abstract_state(config, model_config, tx)
    state_sh = sharding.state_shardings(abstract, mesh)
    batch_sh = sharding.batch_sharding(mesh)
    pipeline = MaskPipeline(config, model_config.vit.image_size, model_config.vit.patch_size)
    data = make_data(config, model_config) if data is None else data

    start = ckpt.latest_step() if config.resume else None
    if start is not None:
        target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, state_sh)
        state, data_state, _ = ckpt.restore(start, target)
        data.train.set_state(data_state)
    else:
        start = 0
        _, state = init_state(config, model_config, tx)
        state = jax.device_put(state, state_sh)
    metrics_path = path / METRICS_FILE
    rows = _read_rows(metrics_path, upto=start)
    if jax.process_index() == 0:
        _write_rows(metrics_path, rows)

    step_fn = make_train_step(config, model_config, graphdef, tx, pipeline, state_sharding=state_sh,
                              batch_sharding=batch_sh)
    eval_fn = make_eval_step(config, model_config, graphdef, pipeline)
    val_key = rng_streams(config.seed)["val"]
    local_batch = config.batch_size // jax.process_count()  # rows each process loads
    lead = jax.process_index() == 0  # the process that writes metrics
    val_batches = [sharding.shard_batch(check_batch(b, model_config, local_batch), mesh) for b in data.val]

    def validate(state) -> dict[str, float]:
        params = state.ema if state.ema is not None else state.params
        ms = [eval_fn(params, jax.random.fold_in(val_key, i), b) for i, b in enumerate(val_batches)]
        return {k: float(np.mean([jax.device_get(m[k]) for m in ms])) for k in ms[0]} if ms else {}

    def log(row: dict) -> None:
        rows.append(row)
        if lead:
            with open(metrics_path, "a") as f:
                f.write(json.dumps(row) + "\n")

    if lead and jax.default_backend() == "cpu":  # the first step and validation compile first
        print(f"{config.name}: compiling the train and validation steps (minutes on a small CPU, where XLA may "
              "print a 'Very slow compile' banner: harmless, training then runs)", file=sys.stderr, flush=True)
    if start == 0 and val_batches:
        log({"step": 0, **validate(state)})
    bar = None
    if config.progress and lead:
        from tqdm import tqdm

        bar = tqdm(total=config.num_train_steps, initial=start, desc=config.name, unit="step", dynamic_ncols=True)
    with _StopOnSigterm() as stop:
        t0 = time.perf_counter()
        for s in range(start + 1, config.num_train_steps + 1):
            batch = sharding.shard_batch(check_batch(next(data.train), model_config, local_batch), mesh)
            state, metrics = step_fn(state, batch)
            last = s == config.num_train_steps or stop.requested
            if stop.requested and lead:
                print(f"SIGTERM: stopping after step {s} (checkpointed; --resume continues)", flush=True)
            row: dict[str, Any] = {}
            if s % config.log_interval == 0 or last:
                row = {"step": s, **{k: float(v) for k, v in jax.device_get(metrics).items()}}
            if (config.val_interval and s % config.val_interval == 0) or last:
                row = {"step": s, **row, **validate(state)}
            if row:
                row["time_s"] = round(time.perf_counter() - t0, 3)
                log(row)
                if bar is not None:
                    bar.set_postfix({k: f"{row[k]:.4f}" for k in ("loss", "val_loss") if k in row})
            if s % config.save_interval == 0 or last:
                ckpt.save(s, state, data.train.get_state(), data.extra)
            if bar is not None:
                bar.update(1)
            if last:
                break
    if bar is not None:
        bar.close()
    ckpt.close()
    return rows


class _StopOnSigterm:
    """A SIGTERM sets `requested` (the loop finishes its step, saves and returns); main thread only."""

    def __init__(self):
        self.requested = False
        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame) -> None:
        self.requested = True

    def __enter__(self) -> "_StopOnSigterm":
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
            self._old = None


def load_checkpoint(config: TrainConfig, step: int | None = None, ema: bool = True):
    """(graphdef, params, extra, step) of a checkpoint of `config` (latest step by default; the
    EMA params if the run kept them and `ema`); extra: the JSON kept with it (norm stats, ...).
    The reader is `cloak_jax.runs.load_checkpoint` (deployment's too)."""
    return runs.load_checkpoint(config, step, ema)


def load_params(config: TrainConfig, step: int | None = None, ema: bool = True):
    """(graphdef, params) of a checkpoint of `config` (`load_checkpoint` without the rest)."""
    return load_checkpoint(config, step, ema)[:2]


__all__ = ["Data", "STEP_KEYS", "data_config", "load_checkpoint", "load_params", "make_data", "train"]
