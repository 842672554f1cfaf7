"""The input pipeline: episodes -> model batches, on grain, with exact resume.

Batch contract (numpy, one dict per batch; B = per-process batch = batch_size / process_count;
L = max_token_len; H = action_horizon = 16):

  wrist         uint8   [B, 224, 224, 3]  wrist image, letterboxed (`cloak_jax.letterbox`; DROID's
                                          180 x 320 -> 126 image rows, 49 px of 0 above and below)
  exterior      uint8   [B, 224, 224, 3]  one exterior camera, letterboxed the same way
  state         float32 [B, 8]            7 joints + gripper, quantile-normalized (q01 -> -1, q99 -> 1)
  actions       float32 [B, H, 8]         joint-position targets + gripper, same normalization
                                          (delta_actions: the arm's targets minus `state`'s raw
                                          joints, normalized by the deltas' own statistics)
  qpos_src      float32 [B, 8]            RAW state: 7 joints (rad) + gripper g in [0, 1]
                                          (**0 = open, 1 = closed**, clipped to [0, 1]) for mask rendering
  T_ee_cam      float32 [B, 4, 4]         wrist camera (OpenCV optical frame) -> flange (DROID EE frame)
  tokens        int32   [B, L]            "Task: ..., State: <256-bin discretized normalized state>;\\nAction: "
  token_mask    bool    [B, L]            True on real tokens
  episode_index int32   [B]
  frame_index   int32   [B]

Images stay uint8 (the model wants float [-1, 1]: x / 127.5 - 1 on device). No mask is loaded:
the train step renders the wrist mask from (qpos_src, T_ee_cam) straight into the letterboxed
224 x 224 frame (`cloak_jax.train.masks`: intrinsics letterboxed with `cloak_jax.letterbox`, the
same geometry that letterboxes `wrist`), so it stays aligned with it.

Pipeline (grain `DataLoader`): IndexSampler over the split's frames (shuffled by `seed`,
sharded by `jax.process_index()` / `jax.process_count()`), the data source decodes the two
frames (grain's reader threads decode in parallel; opencv releases the GIL), a per-sample map
normalizes and tokenizes, `Batch`, and a per-batch map letterboxes on the CPU device (so a GPU
host never ships raw frames to the accelerator here). Per-frame choices (which exterior camera,
which of DROID's up to three instructions) are a hash of (seed, frame): fixed across epochs.
The iterator's `get_state()` (a JSON-able dict) / `set_state(dict)` resume exactly, given the
same DataConfig (worker_count included: grain splits records over workers, so the order
depends on it).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import warnings
from pathlib import Path

import grain
import jax
import numpy as np

from cloak_jax.data import normalization as nrm
from cloak_jax.data.episodes import ACTION_HORIZON, STATE_DIM, Episodes
from cloak_jax.letterbox import letterbox
from cloak_jax.model.tokenizer import PromptTokenizer, text_tokenizer

BATCH_KEYS = ("wrist", "exterior", "state", "actions", "qpos_src", "T_ee_cam", "tokens", "token_mask",
              "episode_index", "frame_index")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What the loader reads and how it batches (one home for the data hyperparameters)."""

    root: str  # dataset folder in a LeRobot layout, v2.1 or v3.0 (meta/info.json inside)
    calibration_table: str | None = None  # JSON-lines per-episode T_ee_cam; None: the dataset's extrinsics
    norm_stats: str | None = None  # openpi norm_stats.json; None: <root>/meta/norm_stats.json
    batch_size: int = 32  # global batch; each process loads batch_size / process_count
    seed: int = 0  # shuffling and per-frame choices
    val_fraction: float = 0.05  # validation share of the kept episodes
    split_seed: int = 0  # which episodes are validation (keep fixed across runs)
    action_horizon: int = ACTION_HORIZON  # H, actions per chunk
    image_size: int = 224  # square letterbox size, px
    max_token_len: int = 200  # prompt token budget (must match the model config)
    tokenizer: str = "byte"  # "byte" (offline ByteTokenizer) or a SentencePiece tokenizer.model path
    read_threads: int = 8  # grain reader threads (video decoding)
    worker_count: int = 0  # grain worker processes (0: in-process)
    frame_cache: str | None = None  # folder of decoded frames (`cloak_jax.data.frame_cache`), built on
    #   first use; None: decode the videos per sample. Same samples either way.
    state_dropout: float = 0.0  # train split: share of samples whose prompt carries no state tokens (a
    #   fresh draw per visit, from the sampler's seed: resumable); val: never (deployment sends the state)
    delta_actions: bool = False  # arm targets relative to the chunk's first state (openpi's DeltaActions;
    #   the gripper stays absolute), normalized by their own statistics (norm_stats_delta.json)

    def __post_init__(self):
        for name in ("batch_size", "action_horizon", "image_size", "max_token_len", "read_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"DataConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.worker_count < 0:
            raise ValueError(f"DataConfig.worker_count must be >= 0, got {self.worker_count}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"DataConfig.val_fraction must lie in [0, 1), got {self.val_fraction}")
        if not 0.0 <= self.state_dropout < 1.0:
            raise ValueError(f"DataConfig.state_dropout must lie in [0, 1), got {self.state_dropout} (1 would "
                             f"train a model that never sees the state it is always given at deployment)")
        if self.tokenizer != "byte" and not Path(self.tokenizer).is_file():
            raise FileNotFoundError(f"DataConfig.tokenizer: {self.tokenizer} is neither 'byte' nor a file "
                                    f"(give the path of a SentencePiece tokenizer.model)")


def make_tokenizer(config: DataConfig) -> PromptTokenizer:
    return PromptTokenizer(text_tokenizer(config.tokenizer), config.max_token_len, on_overflow="truncate")


def _choice(seed: int, e: int, t: int, what: str) -> int:
    h = hashlib.blake2b(f"{what}:{seed}:{e}:{t}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little")


class FrameSource(grain.sources.RandomAccessDataSource):
    """grain data source: record i of a split -> raw sample (decoded frames, raw state/actions)."""

    def __init__(self, episodes: Episodes, split: str, seed: int, frames=None):
        self.episodes, self.split, self.seed, self.frames = episodes, split, seed, frames
        self._n = episodes.num_frames(split)

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        # grain stores this in the iterator state and refuses to resume on a different one:
        # same split, seed and kept episodes (indices and lengths) -- not the folder's path.
        return (f"FrameSource(split={self.split!r}, seed={self.seed}, frames={self._n}, "
                f"episodes={self.episodes.split_digest(self.split)})")

    def __getitem__(self, i: int) -> dict:
        e, t = self.episodes.locate(self.split, int(i))
        return self.episodes.sample(e, t, exterior=_choice(self.seed, e, t, "exterior"),
                                    prompt=_choice(self.seed, e, t, "prompt"), frames=self.frames)


class DropState(grain.transforms.RandomMap):
    """Per sample, with probability p: mark it to be tokenized without its state (state dropout).

    A model that reads the arm's state in its prompt can predict an expert's next actions from the
    state alone along most of a demonstration, and then barely looks at the images (docs/sim_benchmark.md,
    attempt 4). Without the state, only the images say where to go. grain seeds `rng` per record
    from the sampler's seed, so the draws are reproducible and resume exactly."""

    def __init__(self, p: float):
        self.p = float(p)

    def random_map(self, s: dict, rng: np.random.Generator) -> dict:
        return {**s, "drop_state": bool(rng.random() < self.p)}


class ToModelInputs(grain.transforms.Map):
    """Per sample: normalize state/actions, tokenize prompt + discretized state (the prompt alone if
    `DropState` marked it), keep raw qpos."""

    def __init__(self, stats: nrm.NormStats, tokenizer: PromptTokenizer, delta_actions: bool = False):
        self.stats, self.tokenizer, self.delta_actions = stats, tokenizer, delta_actions

    def map(self, s: dict) -> dict:
        state = nrm.normalize(s["state"], self.stats["state"])
        actions = nrm.to_delta(s["actions"], s["state"]) if self.delta_actions else s["actions"]
        tokens, mask = self.tokenizer.tokenize(s["prompt"], None if s.get("drop_state") else state)
        qpos = np.asarray(s["state"], np.float32).copy()
        qpos[7] = np.clip(qpos[7], 0.0, 1.0)
        return {"wrist": s["wrist"], "exterior": s["exterior"], "state": state,
                "actions": nrm.normalize(actions, self.stats["actions"]), "qpos_src": qpos,
                "T_ee_cam": np.asarray(s["T_ee_cam"], np.float32), "tokens": tokens, "token_mask": mask,
                "episode_index": np.int32(s["episode_index"]), "frame_index": np.int32(s["frame_index"])}


@functools.lru_cache(maxsize=8)
def _letterbox_fn(size: int):
    return jax.jit(lambda x: letterbox(x, size, size))


class LetterboxImages(grain.transforms.Map):
    """Per batch: letterbox `wrist` and `exterior` [B, h, w, 3] uint8 on the CPU device."""

    def __init__(self, size: int):
        self.size = size

    def map(self, b: dict) -> dict:
        try:
            cpu = jax.devices("cpu")[0]
        except RuntimeError:  # JAX_PLATFORMS without cpu: letterbox on the default device instead
            cpu = jax.devices()[0]
        f = _letterbox_fn(self.size)
        out = dict(b)
        for k in ("wrist", "exterior"):
            out[k] = np.asarray(jax.device_get(f(jax.device_put(b[k], cpu))))
        return out


def norm_stats_path(config: DataConfig) -> Path:
    return Path(config.norm_stats) if config.norm_stats else nrm.default_path(Path(config.root), config.delta_actions)


DELTA_STATS_MAX_FRAMES = 1_000_000  # delta statistics read every k-th frame's chunk beyond this many frames


def delta_action_rows(episodes: Episodes, split: str, max_frames: int = DELTA_STATS_MAX_FRAMES) -> np.ndarray:
    """[n * H, 8]: every action of every frame's chunk as `normalization.to_delta` makes it (the
    rows the delta statistics are over); frames in steps of ceil(N / max_frames) on a larger split."""
    eps = episodes.episodes(split)
    total = episodes.num_frames(split)
    stride = max(1, -(-total // max_frames))
    rows, offset = [], 0
    for e in eps:
        ep = episodes.episode(int(e))
        n = ep["length"]
        t = np.arange((-offset) % stride, n, stride)  # a global stride across episode boundaries
        offset += n
        if len(t) == 0:
            continue
        chunks = episodes.action_chunk(int(e), t)
        rows.append(nrm.to_delta(chunks, ep["state"][t]).reshape(-1, chunks.shape[-1]))
    return np.concatenate(rows) if rows else np.zeros((0, STATE_DIM), np.float32)


def open_episodes(config: DataConfig) -> Episodes:
    return Episodes(Path(config.root), calibration_table=config.calibration_table,
                    val_fraction=config.val_fraction, split_seed=config.split_seed,
                    action_horizon=config.action_horizon)


def open_frame_cache(config: DataConfig, episodes: Episodes):
    """`config.frame_cache` opened for these episodes (built when missing; None when not configured)."""
    if config.frame_cache is None:
        return None
    from cloak_jax.data.frame_cache import FrameCache

    return FrameCache.ensure(episodes, Path(config.frame_cache))


def write_norm_stats(config: DataConfig, episodes: Episodes | None = None) -> Path:
    """Compute q01/q99 (and mean/std) of state and actions over the train split and save them
    at `norm_stats_path(config)` (openpi's norm_stats.json format), with the split they came
    from under "source" (`Episodes.split_digest("train")`, counts, val_fraction, split_seed)."""
    episodes = episodes or open_episodes(config)
    state, actions = episodes.frames_of("train")
    source = {"split": "train", "digest": episodes.split_digest("train"),
              "episodes": int(len(episodes.episodes("train"))), "frames": int(len(state)),
              "val_fraction": config.val_fraction, "split_seed": config.split_seed,
              "calibration_table": None if config.calibration_table is None else str(config.calibration_table)}
    if config.delta_actions:
        actions = delta_action_rows(episodes, "train")
        source.update(actions="delta", action_horizon=episodes.action_horizon)
    return nrm.save_norm_stats(nrm.compute_norm_stats(state, actions), norm_stats_path(config), source)


def stale_norm_stats(config: DataConfig, episodes: Episodes) -> str | None:
    """Why the statistics at the default path do not belong to this config's train split (None:
    they do, or they are missing, or they carry no split record — written before records existed
    or copied in; `make_loader` warns about those —, or `config.norm_stats` names a file
    explicitly: an explicit file, e.g. openpi's DROID statistics, is used as given)."""
    path = norm_stats_path(config)
    if config.norm_stats or not path.is_file():
        return None
    src = nrm.norm_stats_source(path)
    digest = episodes.split_digest("train")
    if src is not None and config.delta_actions and src.get("action_horizon") != episodes.action_horizon:
        return (f"{path} holds delta statistics over chunks of {src.get('action_horizon')} actions, but this "
                f"config's chunks have {episodes.action_horizon}")
    if src is None or src.get("digest") == digest:
        return None
    return (f"{path} holds statistics of train split {src.get('digest')} ({src.get('episodes')} episodes, "
            f"val_fraction {src.get('val_fraction')}, split_seed {src.get('split_seed')}, calibration table "
            f"{src.get('calibration_table')}), but this config's train split is {digest} "
            f"({len(episodes.episodes('train'))} episodes, val_fraction {config.val_fraction}, "
            f"split_seed {config.split_seed}, calibration table {config.calibration_table})")


def ensure_norm_stats(config: DataConfig, episodes: Episodes | None = None) -> str | None:
    """Write the default-path statistics when missing or stale (`stale_norm_stats`: another
    split's). A file without a split record and an explicit `config.norm_stats` are never
    rewritten. Returns what was done (None: nothing). Multi-process: call it on one process."""
    if config.norm_stats:
        return None
    episodes = episodes or open_episodes(config)
    path = norm_stats_path(config)
    why = "missing" if not path.is_file() else stale_norm_stats(config, episodes)
    if why is None:
        return None
    write_norm_stats(config, episodes)
    return f"recomputed {path} over the train split ({why})"


@dataclasses.dataclass
class Loader:
    """A grain DataLoader yielding contract batches, plus what the trainer checkpoints with it."""

    data_loader: grain.DataLoader
    episodes: Episodes
    norm_stats: nrm.NormStats
    batch_size: int  # per process

    def __iter__(self) -> "LoaderIterator":
        return LoaderIterator(iter(self.data_loader))


class LoaderIterator:
    """next() -> contract batch; get_state() -> a JSON-able dict; set_state(dict) resumes exactly.

    The state is grain's (sampler position per worker, plus the sampler's and data source's
    `repr`, which grain checks on restore: a state from another split, seed, worker count or
    episode set is refused). `grain_iterator` is the underlying `grain.DataLoaderIterator`.
    """

    def __init__(self, grain_iterator):
        self.grain_iterator = grain_iterator

    def __iter__(self) -> "LoaderIterator":
        return self

    def __next__(self) -> dict:
        return next(self.grain_iterator)

    def get_state(self) -> dict:
        return json.loads(self.grain_iterator.get_state())

    def set_state(self, state: dict | bytes) -> None:
        self.grain_iterator.set_state(state if isinstance(state, bytes) else json.dumps(state, indent=4).encode())


def make_loader(config: DataConfig, split: str = "train", *, shuffle: bool | None = None,
                num_epochs: int | None = None, drop_remainder: bool = True, episodes: Episodes | None = None,
                shard_index: int | None = None, shard_count: int | None = None) -> Loader:
    """The loader of one split.

    shuffle: default True for "train", False for "val". num_epochs: None = repeat forever
    (train default), 1 for one pass (val default). shard_index / shard_count: this process's
    shard (default `jax.process_index()` / `jax.process_count()`); each shard sees a disjoint
    1 / shard_count of the records and loads batch_size / shard_count per batch.
    """
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    shard_index = jax.process_index() if shard_index is None else shard_index
    shard_count = jax.process_count() if shard_count is None else shard_count
    if config.batch_size % shard_count:
        raise ValueError(f"batch_size {config.batch_size} is not divisible by the {shard_count} processes; "
                         f"pick a multiple of {shard_count}")
    per_process = config.batch_size // shard_count
    episodes = episodes or open_episodes(config)
    n = episodes.num_frames(split)
    if n < config.batch_size and drop_remainder:
        raise ValueError(f"split {split!r} has {n} frames, fewer than batch_size {config.batch_size} "
                         f"({episodes.report.summary()}); lower batch_size or add episodes")
    stats = nrm.load_norm_stats(norm_stats_path(config))
    stale = stale_norm_stats(config, episodes)
    if stale:
        raise ValueError(f"{stale}; recompute them with cloak_jax.data.write_norm_stats(config) (the trainer "
                         f"does so itself), or name a file on purpose with DataConfig(norm_stats=...)")
    if not config.norm_stats and nrm.norm_stats_source(norm_stats_path(config)) is None:
        warnings.warn(f"{norm_stats_path(config)} records no train split (written before split records, or copied "
                      f"in): it is used as it is, whichever split it came from. To recompute it over this split, "
                      f"delete it or call cloak_jax.data.write_norm_stats(config); to keep a file on purpose, name "
                      f"it with DataConfig(norm_stats=...)", UserWarning, stacklevel=2)
    shuffle = (split == "train") if shuffle is None else shuffle
    num_epochs = (None if split == "train" else 1) if num_epochs is None else num_epochs
    shard = grain.sharding.ShardOptions(shard_index=shard_index, shard_count=shard_count, drop_remainder=True)
    sampler = grain.samplers.IndexSampler(num_records=n, shard_options=shard, shuffle=shuffle,
                                          num_epochs=num_epochs, seed=config.seed)
    drop = [DropState(config.state_dropout)] if split == "train" and config.state_dropout > 0 else []
    ops = [*drop, ToModelInputs(stats, make_tokenizer(config), config.delta_actions),
           grain.transforms.Batch(batch_size=per_process, drop_remainder=drop_remainder),
           LetterboxImages(config.image_size)]
    read = grain.ReadOptions(num_threads=config.read_threads, prefetch_buffer_size=2 * per_process)
    source = FrameSource(episodes, split, config.seed, frames=open_frame_cache(config, episodes))
    dl = grain.DataLoader(data_source=source, sampler=sampler, operations=ops,
                          worker_count=config.worker_count, read_options=read)
    return Loader(dl, episodes, stats, per_process)
