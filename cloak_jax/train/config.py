"""Training configs: one frozen dataclass (`TrainConfig`) and a registry of named TOML files.

Named configs live in `cloak_jax/train/configs/<name>.toml` (package data, read with
`importlib.resources`, so an installed package finds them), one file per (scale, variant), e.g.
`debug_cloak.toml`; a file sets only the fields that differ from the defaults below, and
`[augment]` holds `AugmentConfig` fields. `get_config(name)` loads one; an unknown config name
or an unknown field (a typo) is an error that names the closest match. The command line
(`experiments/train.py --config NAME --field value ...`, tyro) only overrides fields.

Variants (the paper's comparison, §5 and supplement "Baseline Details"):

  cloak    render the source mask, augment it (roll-fill + capsules + disks), vote the patch mask
  noaug    render the source mask, roll-fill the body pixels, vote; no capsules, no disks
  overlap  render the source mask, add the KNOWN target's mask T(g) instead of capsules, then
           remove disks (`cloak_jax.augment.overlap`); roll-fill on the source mask
  nomask   no mask at all (pi0.5-DROID): the wrist image is fed as is

Validation batches (every variant but nomask) get the construction step only: the rendered
source mask (plus T(g) for overlap), no fill, no augmentation, as at deployment (paper §4.1).
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import importlib.resources
import json
import os
import tomllib
import typing
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, Literal

from cloak_jax.augment import AugmentConfig
from cloak_jax.model.config import POSEMBS

Variant = Literal["cloak", "noaug", "overlap", "nomask"]  # a Literal, so `--help` lists the choices
VARIANTS: tuple[str, ...] = typing.get_args(Variant)
# The shipped named configs: package data beside this module (an installed wheel has them too).
CONFIGS_DIR: Traversable = importlib.resources.files(__package__) / "configs"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run reads. Every field is a tyro flag (`--num-train-steps 10`)."""

    name: str = "custom"  # registry name (the TOML file's stem); a checkpoint remembers it
    variant: Variant = "cloak"  # the paper's comparison (cloak_jax.train.config's docstring)
    model: str = "debug"  # cloak_jax.model config name: debug | tiny | small | pi05
    compute_dtype: str | None = None  # override the model's compute dtype (float32 | bfloat16); params stay float32
    remat: bool | None = None  # override the model's remat (rematerialize scanned layers in backward)
    max_token_len: int | None = None  # override the model's prompt token budget (must fit the data's prompts)
    action_horizon: int | None = None  # override the model's chunk length H (<= the data's 16 actions per
    #   sample, cloak_jax.data.episodes.ACTION_HORIZON)
    vit_posemb: str | None = None  # override the ViT's position embeddings: learn | sincos2d (fixed, for
    #   from-scratch training: nearby patches get nearby codes); openpi's weights need learn
    init_weights: str | None = None  # openpi pi0.5 params dir (orbax) to start from; None: random init
    init_vision: str | None = None  # experiments/pretrain_vision.py's .npz: its ViT into Pi05.img and, from
    #   a --backbone file, its backbone (expert 0) into Pi05.llm; the action expert keeps its init
    vision_lr_scale: float = 1.0  # the ViT's (Pi05.img) updates scaled by this after AdamW: 0 freezes it
    #   (e.g. a pre-trained init_vision kept as trained), 1 trains it like every other parameter
    tokenizer: str = "byte"  # prompt tokenizer: "byte" (offline, random-init models) or a SentencePiece
    #   .model path; openpi's weights need PaliGemma's (gs://big_vision/paligemma_tokenizer.model)
    seed: int = 0  # root PRNG seed: init, per-step noise and augmentation keys

    # ---- data (cloak_jax.data; None = the built-in in-memory toy source, cloak_jax.train.source)
    dataset_dir: str | None = None  # LeRobot-layout root (real DROID or the synthetic dataset)
    make_fixture: bool = False  # generate the small synthetic fixture at dataset_dir if it is missing
    calibration_table: str | None = None  # per-episode T_ee_cam table (JSON lines); None: the dataset's
    norm_stats: str | None = None  # openpi norm_stats.json used as given; None: <dataset>/meta/norm_stats.json
    #   (recomputed over the train split when missing or another split's)
    val_fraction: float = 0.05  # share of kept episodes held out for validation (deterministic by episode)
    data_workers: int = 0  # grain worker processes (0: in-process; the data order depends on it)
    data_read_threads: int = 8  # grain reader threads (video decoding)
    frame_cache: str | None = None  # decoded-frame folder (cloak_jax.data.frame_cache), built on first use;
    #   None: decode videos per sample (same batches either way)
    state_dropout: float = 0.0  # share of training samples whose prompt carries no state tokens, so the
    #   model has to read the images (cloak_jax.data.pipeline.DropState); deployment always sends the state
    delta_actions: bool = False  # predict the arm's targets relative to the current state (openpi's
    #   DeltaActions; gripper absolute), normalized by the deltas' statistics; deployment adds the state back
    batch_size: int = 4  # global batch (split over every device of the mesh)
    num_val_batches: int = 2  # batches per validation (the same batches every time)
    toy_episodes: int = 8  # toy source only: episodes to generate
    toy_frames: int = 16  # toy source only: frames per episode

    # ---- source embodiment and masks
    source_embodiment: str = "franka_robotiq"  # cloak_jax.robots name of the data's robot
    wrist_src_hw: tuple[int, int] = (180, 320)  # wrist frame size before letterboxing (DROID)
    mask_dilate_px: int = 2  # dilate the rendered mask (px of the 224 frame) to absorb calibration error
    augment: AugmentConfig = AugmentConfig()  # the paper's augmentation ranges
    image_augment: bool = True  # openpi's image augmentation while training (cloak_jax.augment.image):
    #   exterior crop 95 % + rotate +-5 deg, colour jitter on every camera (the wrist: jitter only)
    overlap_targets: tuple[str, ...] = ("franka_umi",)  # overlap only: KNOWN targets, one drawn per sample
    overlap_keyframes: int = 5  # overlap only: target masks rendered at g = 0 .. 1 (SDF-blended)

    # ---- optimizer (optax): AdamW, linear warmup then cosine decay, global-norm clipping
    learning_rate: float = 1e-3  # peak learning rate
    warmup_steps: int = 10  # linear warmup learning_rate / (warmup_steps + 1) -> learning_rate (openpi's)
    decay_steps: int = 1000  # cosine decay length (incl. warmup), independent of num_train_steps
    end_lr_frac: float = 0.1  # final lr = end_lr_frac * learning_rate
    weight_decay: float = 1e-4  # decoupled, on >= 2-D params only
    b1: float = 0.9  # Adam beta1
    b2: float = 0.95  # Adam beta2
    clip_grad_norm: float = 1.0  # global-norm clipping
    ema_decay: float | None = None  # EMA of params (e.g. 0.99); None: no EMA
    num_noise: int = 1  # flow-matching (noise, t) draws per example (Pi05.compute_loss)

    # ---- loop, logging, checkpoints
    num_train_steps: int = 100  # total steps; raise it and --resume to extend a run
    log_interval: int = 1  # steps between metrics rows
    val_interval: int = 50  # steps between validations (0: only at the end)
    save_interval: int = 50  # steps between checkpoints (the last step is always saved)
    keep_checkpoints: int = 2  # checkpoints kept on disk
    checkpoint_dir: str = "out/train/custom"  # checkpoints, metrics.jsonl (experiments/train.py adds loss.png)
    resume: bool = False  # continue from the latest checkpoint in checkpoint_dir
    overwrite: bool = False  # wipe checkpoint_dir first
    progress: bool = True  # tqdm progress bar

    # ---- sharding (cloak_jax.train.sharding)
    fsdp: int = 1  # size of the mesh's fsdp axis; the data axis gets the remaining devices

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r} unknown;{_hint(self.variant, VARIANTS)} choose from {VARIANTS}")
        if self.compute_dtype not in (None, "float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be float32, bfloat16 or None, got {self.compute_dtype!r}")
        for f in ("batch_size", "num_train_steps", "log_interval", "save_interval", "keep_checkpoints",
                  "fsdp", "num_noise", "decay_steps", "overlap_keyframes"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"TrainConfig.{f} must be >= 1, got {getattr(self, f)}")
        if self.warmup_steps < 0 or self.warmup_steps >= self.decay_steps:
            raise ValueError(f"need 0 <= warmup_steps < decay_steps, got {self.warmup_steps}, {self.decay_steps}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1) or None, got {self.ema_decay}")
        if self.vit_posemb is not None and self.vit_posemb not in POSEMBS:
            raise ValueError(f"vit_posemb must be one of {POSEMBS} or None (the model's), got {self.vit_posemb!r}")
        if self.action_horizon is not None and not 1 <= int(self.action_horizon) <= 16:
            raise ValueError(f"action_horizon must be in 1 .. 16 (the data's actions per sample) or None, "
                             f"got {self.action_horizon}")
        if self.mask_dilate_px < 0:
            raise ValueError(f"mask_dilate_px must be >= 0, got {self.mask_dilate_px}")
        if self.init_weights and self.vit_posemb not in (None, "learn"):
            raise ValueError(f"init_weights = {self.init_weights!r} (openpi's pi0.5) has learned ViT position "
                             f"embeddings; vit_posemb = {self.vit_posemb!r} has none to load them into. Drop "
                             "--vit-posemb (or pass learn) to start from openpi's weights")
        if not 0.0 <= self.vision_lr_scale <= 1.0:
            raise ValueError(f"vision_lr_scale must be in [0, 1] (0 freezes the ViT, 1 trains it as the rest), "
                             f"got {self.vision_lr_scale}")
        if self.init_vision and self.init_weights:
            raise ValueError(f"init_vision = {self.init_vision!r} and init_weights = {self.init_weights!r} both set "
                             "the ViT: give one (openpi's weights include theirs)")
        if self.init_weights and self.tokenizer == "byte":
            raise ValueError(f"init_weights = {self.init_weights!r} (openpi's pi0.5) reads prompts in PaliGemma's "
                             f"SentencePiece vocabulary, but tokenizer = 'byte' would feed it byte ids (id 1 is "
                             f"Gemma's <eos>, bytes land on its special tokens); set tokenizer = the path of "
                             f"paligemma_tokenizer.model (gs://big_vision/paligemma_tokenizer.model)")
        if self.resume and self.overwrite:
            raise ValueError("--resume and --overwrite contradict each other: pick one")

    def replace(self, **kw) -> TrainConfig:
        return dataclasses.replace(self, **kw)

    def model_config(self):
        """The `cloak_jax.model.ModelConfig` this run trains (with the dtype/remat/token overrides)."""
        from cloak_jax import runs

        return runs.model_config(self)

    def fingerprint(self) -> dict[str, Any]:
        """Fields that determine the training trajectory; a checkpoint must agree on all of them.

        Left out: fields that only say how long to run, how often to log/validate/save, where to
        write, and how to shard (sharding changes results only within float tolerance).
        """
        d = dataclasses.asdict(self)
        for f in _RUN_ONLY_FIELDS:
            d.pop(f)
        return json.loads(json.dumps(d))  # tuples -> lists, as they come back from JSON

    def fingerprint_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.fingerprint(), sort_keys=True).encode()).hexdigest()[:16]


_RUN_ONLY_FIELDS = ("data_read_threads", "frame_cache", "make_fixture", "num_train_steps", "log_interval",
                    "val_interval", "save_interval", "keep_checkpoints", "checkpoint_dir", "resume", "overwrite",
                    "progress", "fsdp", "num_val_batches")


def _hint(name: str, choices) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.0)
    return f" did you mean {close[0]!r}?" if close else ""


def _folder(configs_dir: str | os.PathLike | Traversable) -> Traversable:
    return Path(configs_dir) if isinstance(configs_dir, (str, os.PathLike)) else configs_dir


def config_names(configs_dir: str | os.PathLike | Traversable = CONFIGS_DIR) -> list[str]:
    """Names of the TOML configs in `configs_dir` (default: the shipped ones)."""
    return sorted(p.name.removesuffix(".toml") for p in _folder(configs_dir).iterdir()
                  if p.name.endswith(".toml") and p.is_file())


def from_dict(d: dict[str, Any], name: str, source: str = "<dict>") -> TrainConfig:
    """Build a TrainConfig from a (TOML) dict; unknown keys are errors naming the closest field."""
    d = dict(d)
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    aug_fields = {f.name for f in dataclasses.fields(AugmentConfig)}
    for k in d:
        if k not in fields:
            raise ValueError(f"{source}: unknown field {k!r};{_hint(k, fields)} (TrainConfig fields: {sorted(fields)})")
    aug = d.pop("augment", {})
    for k in aug:
        if k not in aug_fields:
            raise ValueError(f"{source}: unknown [augment] field {k!r};{_hint(k, aug_fields)}")
    aug = AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in aug.items()})
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    if "name" in d and d["name"] != name:
        raise ValueError(f"{source}: name = {d['name']!r} but the file is {name!r}.toml; drop the name field")
    d["name"] = name
    d.setdefault("checkpoint_dir", f"out/train/{name}")
    return TrainConfig(**d, augment=aug)


def get_config(name: str, configs_dir: str | os.PathLike | Traversable = CONFIGS_DIR) -> TrainConfig:
    """Load a named config (`<configs_dir>/<name>.toml`, default: the shipped ones) or a path to a
    .toml file.

    A typo in the name raises ValueError naming the closest config.
    """
    path: Traversable = Path(name)
    if name.endswith(".toml"):
        if not path.is_file():
            raise FileNotFoundError(f"config file {path} does not exist")
        stem = Path(name).stem
    else:
        path, stem = _folder(configs_dir) / f"{name}.toml", name
        if not path.is_file():
            names = config_names(configs_dir)
            raise ValueError(f"unknown train config {name!r};{_hint(name, names)} known: {names}")
    with path.open("rb") as f:
        d = tomllib.load(f)
    return from_dict(d, stem, str(path))


def describe(config: TrainConfig) -> str:
    """One line about a named config: its variant, model, data and length (the CLI's config list)."""
    data = config.dataset_dir or f"toy source ({config.toy_episodes} episodes)"
    return (f"variant {config.variant}, model {config.model}, data {data}, {config.num_train_steps} steps "
            f"at batch {config.batch_size}")
