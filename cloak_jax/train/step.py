"""The train state, the optimizer, and the jitted train / validation steps.

Step functions are pure, `(state, batch) -> (state, metrics)`, built once per run by
`make_train_step` (config, model graphdef, optimizer and mask pipeline bound as static context)
and jitted once with the state donated. The NNX model is split into (graphdef, params) at this
boundary and merged inside the step.

PRNG streams: `root = PRNGKey(config.seed)` is split ONCE into (init, train, val). The train
stream lives in `TrainState.rng`; step s uses `fold_in(train, s)`, split into (noise, mask,
image): flow-matching noise/time, one mask-augmentation key per sample (`MaskPipeline`), and
openpi's image augmentation (`augment.augment_images`, when `config.image_augment`). So the keys
of a step depend on the step number alone, which is what makes a resumed run exact.

Batch (numpy on host, per batch of b; `cloak_jax.data`'s contract, the fields the step reads):

  wrist      uint8   [b, 224, 224, 3]  letterboxed wrist image
  exterior   uint8   [b, 224, 224, 3]  letterboxed exterior image
  qpos_src   float32 [b, 8]            raw arm joints + gripper g in [0, 1] (0 = open)
  T_ee_cam   float32 [b, 4, 4]         the episode's wrist-camera extrinsics
  tokens     int32   [b, l]            prompt incl. discretized state; token_mask bool [b, l]
  actions    float32 [b, t, a]         normalized action chunk; t >= the model's horizon H (the
                                       first H are trained), a <= its action_dim (zero-padded)
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from cloak_jax.model import Batch, ModelConfig
from cloak_jax.observation import model_observation as model_observation  # the shared builder (re-exported)
from cloak_jax.train.config import TrainConfig
from cloak_jax.train.masks import MaskPipeline
from cloak_jax.wrist import WristMasks

STEP_KEYS = ("wrist", "exterior", "qpos_src", "T_ee_cam", "tokens", "token_mask", "actions")


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 [], number of optimizer updates done
    params: nnx.State  # float32 model parameters
    opt_state: Any  # optax state of `make_optimizer`
    ema: nnx.State | None  # EMA of params (None when config.ema_decay is None)
    rng: jax.Array  # uint32 [2] raw key of the train stream (raw: orbax stores it as an array)


def rng_streams(seed: int) -> dict[str, jax.Array]:
    """The root key split once into named raw keys: init, train, val."""
    init, train, val = jax.random.split(jax.random.PRNGKey(seed), 3)
    return {"init": init, "train": train, "val": val}


def lr_schedule(config: TrainConfig) -> optax.Schedule:
    """Linear warmup lr / (warmup_steps + 1) -> lr over warmup_steps, then cosine to end_lr_frac * lr
    at decay_steps. The first update (step 0) already moves the params: openpi's schedule starts
    at peak / (warmup_steps + 1), not at 0 (a step at lr 0 would be wasted)."""
    return optax.warmup_cosine_decay_schedule(
        init_value=config.learning_rate / (config.warmup_steps + 1), peak_value=config.learning_rate,
        warmup_steps=config.warmup_steps,
        decay_steps=config.decay_steps, end_value=config.learning_rate * config.end_lr_frac)


def decays(path) -> bool:
    """Whether AdamW's weight decay applies to the parameter at `path` (a pytree key path): the
    weight matrices and embeddings, not biases, LayerNorm / RMSNorm scales (`*bias`, `*scale`,
    `*norm`). By name, because stacked layers give every per-layer bias or scale a leading layer
    axis, so a "2-D or more" rule would decay them too."""
    keys = [str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path]
    name = next((k for k in reversed(keys) if k not in ("value", "raw_value") and not k.isdigit()), "")
    return not name.endswith(("bias", "scale", "norm"))


def in_vision(path) -> bool:
    """Whether the parameter at `path` (a pytree key path of the model's params) is the ViT's (`Pi05.img`)."""
    k = path[0] if path else None
    return str(getattr(k, "key", getattr(k, "name", k))) == "img"


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW (decoupled weight decay on weight matrices and
    embeddings only: `decays`); the ViT's updates then scaled by `config.vision_lr_scale` (0: frozen;
    its gradients still count in the clipping norm). At the default 1 the chain (and its state) is
    the plain one, so earlier runs resume unchanged."""
    decay_mask = lambda params: jax.tree_util.tree_map_with_path(lambda p, _: decays(p), params)  # noqa: E731
    parts = [optax.clip_by_global_norm(config.clip_grad_norm),
             optax.adamw(lr_schedule(config), b1=config.b1, b2=config.b2, weight_decay=config.weight_decay,
                         mask=decay_mask)]
    if config.vision_lr_scale != 1.0:
        labels = lambda params: jax.tree_util.tree_map_with_path(  # noqa: E731
            lambda p, _: "vision" if in_vision(p) else "rest", params)
        parts.append(optax.multi_transform({"vision": optax.scale(config.vision_lr_scale),
                                            "rest": optax.identity()}, labels))
    return optax.chain(*parts)


def init_state(config: TrainConfig, model_config: ModelConfig, tx: optax.GradientTransformation):
    """(graphdef, TrainState at step 0): the model drawn from the init stream (or openpi weights)."""
    streams = rng_streams(config.seed)
    model = model_config.create(streams["init"])
    if config.init_weights:
        from cloak_jax.model import load_openpi_params, restore_openpi_params

        load_openpi_params(model, restore_openpi_params(config.init_weights, dtype=np.float32))
    if config.init_vision:  # the simulator's stand-in for a pre-trained VLM (cloak_jax.train.vision / .grounding)
        from cloak_jax.train.vision import load_pretrained

        load_pretrained(model, config.init_vision)
    graphdef, params = nnx.split(model, nnx.Param)
    ema = jax.tree.map(jnp.copy, params) if config.ema_decay is not None else None  # own buffers: donated
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), ema=ema,
                       rng=streams["train"])
    return graphdef, state


def abstract_state(config: TrainConfig, model_config: ModelConfig, tx) -> tuple[Any, TrainState]:
    """(graphdef, ShapeDtypeStructs of the TrainState), without allocating anything."""
    from cloak_jax.model import Pi05

    model = nnx.eval_shape(lambda: Pi05(model_config, rngs=nnx.Rngs(params=jax.random.key(0))))
    graphdef, params = nnx.split(model, nnx.Param)

    def build(p):
        return TrainState(step=jnp.zeros((), jnp.int32), params=p, opt_state=tx.init(p),
                          ema=p if config.ema_decay is not None else None, rng=jax.random.PRNGKey(0))

    return graphdef, jax.eval_shape(build, params)


def model_batch(model_config: ModelConfig, batch: dict, wm: WristMasks, image_key: jax.Array | None = None) -> Batch:
    """The model's `Batch`: `model_observation` and the batch's actions fitted to the model."""
    return Batch(observation=model_observation(model_config, batch, wm, image_key),
                 actions=fit_actions(model_config, batch["actions"]))


def fit_actions(model_config: ModelConfig, actions: jax.Array) -> jax.Array:
    """[b, t, a] -> [b, H, action_dim]: the first H steps, action dims zero-padded (openpi)."""
    H, A = model_config.action_horizon, model_config.action_dim
    if actions.ndim != 3 or actions.shape[1] < H or actions.shape[2] > A:
        raise ValueError(f"actions are {actions.shape}; model {model_config.name!r} needs [b, t >= {H}, a <= {A}]")
    actions = actions[:, :H].astype(jnp.float32)
    return jnp.pad(actions, ((0, 0), (0, 0), (0, A - actions.shape[2])))


def _loss_fn(graphdef, num_noise: int):
    def loss(params, rng, batch: Batch):
        return nnx.merge(graphdef, params).compute_loss(rng, batch, num_noise=num_noise)

    return loss


def make_train_step(config: TrainConfig, model_config: ModelConfig, graphdef, tx,
                    pipeline: MaskPipeline, *, state_sharding=None, batch_sharding=None
                    ) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """The jitted `(state, batch) -> (state, metrics)`; state donated.

    Inside: masks rendered + augmented (`pipeline(train=True)`), openpi's image augmentation
    (`config.image_augment`; validation never augments), flow-matching loss and grads,
    clipped AdamW update, EMA. metrics: loss, grad_norm (before clipping), lr, mask_frac (share
    of masked wrist patches). Shardings (optional, `sharding.py`) pin the state's and batch's
    layouts; None lets jit follow its inputs.
    """
    loss_fn = _loss_fn(graphdef, config.num_noise)
    schedule = lr_schedule(config)

    def step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        k_noise, k_mask, k_image = jax.random.split(jax.random.fold_in(state.rng, state.step), 3)
        wm = pipeline(k_mask, batch["wrist"], batch["qpos_src"], batch["T_ee_cam"], train=True)
        mb = model_batch(model_config, batch, wm, k_image if config.image_augment else None)
        loss, grads = jax.value_and_grad(loss_fn)(state.params, k_noise, mb)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema
        if ema is not None:
            d = config.ema_decay
            ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)
        metrics = {"loss": loss, "grad_norm": optax.tree_utils.tree_norm(grads), "lr": schedule(state.step),
                   "mask_frac": jnp.mean(wm.patch_mask.astype(jnp.float32))}
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema=ema), metrics

    kw = {}
    if state_sharding is not None:
        kw = dict(in_shardings=(state_sharding, batch_sharding), out_shardings=(state_sharding, None))
    return jax.jit(step, donate_argnums=0, **kw)


def make_eval_step(config: TrainConfig, model_config: ModelConfig, graphdef, pipeline: MaskPipeline
                   ) -> Callable[[nnx.State, jax.Array, dict], dict]:
    """The jitted `(params, rng, batch) -> metrics` of one validation batch.

    Masks: construction only (`pipeline(train=False)`). metrics: val_loss (flow matching, the
    same noise for a given rng), val_action_mse (mean squared error of a chunk sampled with
    `num_sample_steps` Euler steps against the batch's actions, in normalized units, over the
    robot's action dims only, not the model's padding to `action_dim`).
    """
    loss_fn = _loss_fn(graphdef, 1)

    @jax.jit
    def evaluate(params, rng, batch):
        k_loss, k_sample, k_mask = jax.random.split(rng, 3)
        wm = pipeline(k_mask, batch["wrist"], batch["qpos_src"], batch["T_ee_cam"], train=False)
        mb = model_batch(model_config, batch, wm)
        loss = loss_fn(params, k_loss, mb)
        pred = nnx.merge(graphdef, params).sample_actions(k_sample, mb.observation)
        a = batch["actions"].shape[-1]  # the robot's action dims, not the model's zero padding
        return {"val_loss": loss, "val_action_mse": jnp.mean(jnp.square(pred[..., :a] - mb.actions[..., :a]))}

    return evaluate


def check_batch(batch: dict, model_config: ModelConfig, batch_size: int) -> dict:
    """Host-side check of a data batch (shapes, dtypes, finite actions); returns the step's keys.

    NaN/inf actions should never get here: the loader skips (and counts) such episodes. If one
    does, the error names the episode so it can be found.
    """
    missing = [k for k in STEP_KEYS if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}; a training batch needs {STEP_KEYS} (cloak_jax.data contract)")
    px = model_config.vit.image_size
    b, l = batch_size, (batch["tokens"].shape[1] if np.ndim(batch["tokens"]) == 2 else -1)
    images = f"letterbox images to {px} x {px} uint8"
    expect = {"wrist": ((b, px, px, 3), jnp.uint8, images), "exterior": ((b, px, px, 3), jnp.uint8, images),
              "T_ee_cam": ((b, 4, 4), jnp.floating, "the episode's wrist-camera pose"),
              "qpos_src": ((b, None), jnp.floating, "raw arm joints, then the gripper g"),
              "tokens": ((b, l), jnp.integer, "prompt token ids, [b, l]"),
              "token_mask": ((b, l), jnp.bool_, "True on real prompt tokens, same shape as tokens")}
    for k, (shape, kind, what) in expect.items():
        a = batch[k] if hasattr(batch[k], "dtype") else np.asarray(batch[k])
        ok_shape = len(a.shape) == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape))
        if not (ok_shape and jnp.issubdtype(a.dtype, kind)):  # jnp's issubdtype: bfloat16 is floating
            want = "x".join("n" if s is None else str(s) for s in shape)
            raise ValueError(f"batch[{k!r}] is {a.dtype}{list(a.shape)}, expected {kind.__name__} [{want}] ({what})")
    if batch["tokens"].shape[1] > model_config.max_token_len:
        raise ValueError(f"tokens have length {batch['tokens'].shape[1]} > max_token_len "
                         f"{model_config.max_token_len} of model {model_config.name!r}")
    actions = np.asarray(batch["actions"])
    bad = ~np.isfinite(actions).all(axis=tuple(range(1, actions.ndim)))
    if bad.any():
        eps = np.asarray(batch.get("episode_index", np.full(len(bad), -1)))[bad]
        raise ValueError(f"non-finite actions in {int(bad.sum())} sample(s) (episodes {sorted(set(eps.tolist()))}); "
                         "the loader should skip such episodes (cloak_jax.data counts them)")
    return {k: batch[k] for k in STEP_KEYS}

