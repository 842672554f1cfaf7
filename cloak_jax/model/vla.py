"""Pi05: a pi0.5-style VLA (ViT + Gemma VLM + action expert) with Cloak's masked attention.

Token sequence (axis legend: b batch, n patches per image, l prompt tokens, H action chunk):

  prefix = [cam_0 patches (n) | cam_1 patches (n) | ... | prompt (l)]   expert 0, bidirectional
  suffix = [action_0 ... action_{H-1}]                                   expert 1

  attention: prefix queries read readable prefix keys; suffix queries read readable prefix keys
  and all suffix keys (openpi: ar_mask = [True] + [False] * (H - 1)); the prefix never reads the
  suffix. A key is readable iff its camera is valid (or it is a real prompt token) AND, for the
  cameras in `masked_cameras`, its patch is not masked. Masked patches are never keys: neither in
  the ViT (every layer) nor for any prefix or action query in the backbone.

  RoPE positions = cumsum(camera validity | token mask) - 1 over the prefix, then continue over
  the suffix. They are computed from CAMERA-level validity, never from the patch mask, so masking
  patches never shifts a later token's position (openpi's cumsum(input_mask) would).

!!! FLOW-MATCHING CONVENTION (openpi's, the reverse of many papers) !!!
  t = 1 is PURE NOISE, t = 0 is DATA.  x_t = t * eps + (1 - t) * actions,  target u = eps - actions.
  Training time t ~ Beta(1.5, 1) * 0.999 + 0.001 (more mass near t = 1, the noisy end).
  Sampling integrates dx/dt = v from t = 1 to t = 0 with Euler steps dt = -1 / num_steps.
"""

from __future__ import annotations

import math

import einops
import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from cloak_jax.model.config import Batch, ModelConfig, Observation
from cloak_jax.model.gemma import Gemma
from cloak_jax.model.layers import posemb_sincos
from cloak_jax.model.vit import ViT


def check_observation(cfg: ModelConfig, obs: Observation) -> None:
    """Raise ValueError on a malformed observation (shapes are static, so this works under jit)."""
    missing = [c for c in cfg.cameras if c not in obs.images]
    if missing:
        raise ValueError(f"observation.images lacks camera(s) {missing}; config {cfg.name!r} expects {cfg.cameras}")
    unknown = sorted(set(obs.images) - set(cfg.cameras))
    if unknown:
        raise ValueError(f"observation.images has unknown camera(s) {unknown}; expected {cfg.cameras}")
    if obs.tokens.ndim != 2 or obs.token_mask.shape != obs.tokens.shape:
        raise ValueError(f"tokens {obs.tokens.shape} and token_mask {obs.token_mask.shape} must both be [b, l]")
    b, l = obs.tokens.shape
    if l > cfg.max_token_len:
        raise ValueError(
            f"prompt has {l} tokens, over the budget max_token_len={cfg.max_token_len}; tokenize with "
            "cloak_jax.model.PromptTokenizer, which truncates to the budget (with a warning)"
        )
    px = cfg.vit.image_size
    for c in cfg.cameras:
        if obs.images[c].shape != (b, px, px, 3):
            raise ValueError(f"image {c!r} has shape {obs.images[c].shape}, expected {(b, px, px, 3)} (resize first)")
        if not jnp.issubdtype(obs.images[c].dtype, jnp.floating):
            raise ValueError(f"image {c!r} has dtype {obs.images[c].dtype}; expected float in [-1, 1] (x / 127.5 - 1)")
    need = cfg.masked_cameras if cfg.mask_patches else ()
    for c in need:
        if c not in obs.patch_masks:
            raise ValueError(f"observation.patch_masks lacks camera {c!r} (masked_cameras={cfg.masked_cameras})")
    for c, m in obs.patch_masks.items():
        if c not in cfg.cameras:
            raise ValueError(f"patch_masks has unknown camera {c!r}; expected {cfg.cameras}")
        if m.shape != (b, cfg.vit.num_patches):
            raise ValueError(
                f"patch mask {c!r} has shape {m.shape}, expected {(b, cfg.vit.num_patches)} "
                f"({cfg.vit.grid}x{cfg.vit.grid} patches of {cfg.vit.patch_size} px)"
            )
    if obs.image_masks is not None:
        for c in cfg.cameras:
            if c not in obs.image_masks or obs.image_masks[c].shape != (b,):
                raise ValueError(f"image_masks must map every camera to a bool [b] array; bad/missing {c!r}")


def _camera_valid(cfg: ModelConfig, obs: Observation, c: str) -> jax.Array:
    b = obs.tokens.shape[0]
    return jnp.ones((b,), bool) if obs.image_masks is None else obs.image_masks[c].astype(bool)


def _patch_masked(cfg: ModelConfig, obs: Observation, c: str) -> jax.Array:
    """bool [b, n], True = masked; all False for cameras Cloak does not mask (the exterior)."""
    b, n = obs.tokens.shape[0], cfg.vit.num_patches
    if cfg.mask_patches and c in cfg.masked_cameras:
        return obs.patch_masks[c].astype(bool)
    return jnp.zeros((b, n), bool)


def prefix_masks(cfg: ModelConfig, obs: Observation) -> tuple[Bool[Array, "b s"], Bool[Array, "b s"]]:
    """(position_valid, key_readable) over the prefix [b, cams * n + l].

    position_valid uses camera validity and the token mask only; key_readable also drops
    masked patches.
    """
    n = cfg.vit.num_patches
    tm = obs.token_mask.astype(bool)
    pos = [jnp.repeat(_camera_valid(cfg, obs, c)[:, None], n, axis=1) for c in cfg.cameras]
    key = [p & ~_patch_masked(cfg, obs, c) for p, c in zip(pos, cfg.cameras)]
    return jnp.concatenate(pos + [tm], axis=1), jnp.concatenate(key + [tm], axis=1)


def token_positions(cfg: ModelConfig, obs: Observation) -> tuple[Int[Array, "b s"], Int[Array, "b H"]]:
    """RoPE positions of prefix and suffix tokens; independent of the patch masks by construction."""
    position_valid, _ = prefix_masks(cfg, obs)
    prefix = jnp.cumsum(position_valid, axis=1) - 1
    suffix = jnp.sum(position_valid, axis=1, keepdims=True) + jnp.arange(cfg.action_horizon)[None]
    return prefix.astype(jnp.int32), suffix.astype(jnp.int32)


class Pi05(nnx.Module):
    """The model. `compute_loss(rng, batch)` and `sample_actions(rng, observation)` are jittable."""

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        self.config = config
        D0, D1, A = config.llm.width, config.expert.width, config.action_dim
        self.img = ViT(config.vit, D0, dtype=config.dtype, remat=config.remat, rngs=rngs)
        self.llm = Gemma(config, rngs=rngs)
        # Action-side projections run in float32 (openpi: float32 params, no compute dtype).
        self.action_in_proj = nnx.Linear(A, D1, rngs=rngs)
        self.action_out_proj = nnx.Linear(D1, A, rngs=rngs)
        self.time_mlp_in = nnx.Linear(D1, D1, rngs=rngs)
        self.time_mlp_out = nnx.Linear(D1, D1, rngs=rngs)

    # ------------------------------------------------------------------ embeddings

    def embed_prefix(self, obs: Observation) -> Float[Array, "b s d"]:
        """Image tokens of every camera (masked ViT) then scaled prompt embeddings."""
        cfg = self.config
        b = obs.tokens.shape[0]
        images = jnp.concatenate([obs.images[c] for c in cfg.cameras], axis=0)  # [(c b), h, w, 3]
        any_masked = cfg.mask_patches and bool(cfg.masked_cameras)
        patch_mask = jnp.concatenate([_patch_masked(cfg, obs, c) for c in cfg.cameras]) if any_masked else None
        img = self.img(images, patch_mask)  # [(c b), n, D0]
        img = einops.rearrange(img, "(c b) n d -> b (c n) d", b=b)
        return jnp.concatenate([img, self.llm.embed(obs.tokens)], axis=1)

    def embed_suffix(self, x_t: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(action tokens [b, H, D1], adaRMSNorm condition [b, D1]) in the compute dtype."""
        dt = self.config.dtype
        tokens = self.action_in_proj(x_t.astype(jnp.float32))
        cond = posemb_sincos(t, self.config.expert.width)
        cond = nnx.swish(self.time_mlp_out(nnx.swish(self.time_mlp_in(cond))))
        return tokens.astype(dt), cond.astype(dt)

    def _velocity_out(self, suffix_out: jax.Array) -> jax.Array:
        return self.action_out_proj(suffix_out.astype(jnp.float32))

    # ------------------------------------------------------------------ training

    def velocity(self, obs: Observation, x_t: jax.Array, t: jax.Array) -> Float[Array, "b H a"]:
        """v(x_t, t | obs) with one joint pass of prefix and suffix (the training path)."""
        cfg = self.config
        check_observation(cfg, obs)
        H = cfg.action_horizon
        prefix = self.embed_prefix(obs)
        tokens, cond = self.embed_suffix(x_t, t)
        _, key_readable = prefix_masks(cfg, obs)
        pos0, pos1 = token_positions(cfg, obs)
        b, s0 = key_readable.shape
        # mask[b, query, key]: prefix queries read readable prefix keys; suffix queries also read the suffix.
        key_all = jnp.concatenate([key_readable, jnp.ones((b, H), bool)], axis=1)
        is_suffix_q = jnp.arange(s0 + H) >= s0
        is_prefix_k = jnp.arange(s0 + H) < s0
        mask = key_all[:, None, :] & (is_suffix_q[:, None] | is_prefix_k[None, :])[None]
        _, out, _ = self.llm(prefix, tokens, cond, pos0, pos1, mask)
        return self._velocity_out(out)

    def compute_loss(self, rng: jax.Array, batch: Batch, num_noise: int = 1) -> Float[Array, ""]:
        """Flow-matching MSE, averaged over batch, noise draws, chunk and action dims (a scalar).

        num_noise: (noise, t) draws per example. 1 = openpi (one joint prefix + suffix pass).
        K > 1 runs the prefix once into a KV cache shared by the K suffix passes (the prefix never
        reads the suffix, so this is the same loss), cutting gradient variance for ~free.
        """
        actions = batch.actions.astype(jnp.float32)
        cfg = self.config
        if actions.shape[1:] != (cfg.action_horizon, cfg.action_dim):
            raise ValueError(f"actions {actions.shape}, expected [b, {cfg.action_horizon}, {cfg.action_dim}]")
        b, K = actions.shape[0], num_noise
        noise_rng, time_rng = jax.random.split(rng)
        noise = jax.random.normal(noise_rng, (K, *actions.shape))
        # !!! openpi convention: t = 1 is noise, t = 0 is data. t ~ Beta(1.5, 1) * 0.999 + 0.001.
        t = jax.random.beta(time_rng, 1.5, 1.0, (K, b)) * 0.999 + 0.001
        x_t = t[..., None, None] * noise + (1.0 - t[..., None, None]) * actions[None]
        u_t = noise - actions[None]  # dx_t/dt
        if K == 1:
            v_t = self.velocity(batch.observation, x_t[0], t[0])[None]
        else:
            (k, v), key_readable, pos1 = self.prefix_cache(batch.observation)
            rep = lambda x, axis: jnp.concatenate([x] * K, axis=axis)  # noqa: E731  index = draw * b + example
            cache = ((rep(k, 1), rep(v, 1)), rep(key_readable, 0), rep(pos1, 0))
            v_t = self.suffix_velocity(cache, x_t.reshape(K * b, *x_t.shape[2:]), t.reshape(K * b))
            v_t = v_t.reshape(K, b, *v_t.shape[1:])
        return jnp.mean(jnp.square(v_t - u_t))

    # ------------------------------------------------------------------ inference

    def prefix_cache(self, obs: Observation):
        """Run the prefix once.

        Returns (stacked KV cache (k, v) [L, b, s0, kv heads, h], key_readable [b, s0], suffix
        RoPE positions [b, H]).
        """
        cfg = self.config
        check_observation(cfg, obs)
        prefix = self.embed_prefix(obs)
        _, key_readable = prefix_masks(cfg, obs)
        pos0, pos1 = token_positions(cfg, obs)
        prefix_mask = key_readable[:, None, :]  # [b, 1, s0]: key-only, the same for every prefix query
        _, _, kv_cache = self.llm(prefix, None, None, pos0, None, prefix_mask, return_kv=True)
        return kv_cache, key_readable, pos1

    def suffix_velocity(self, cache, x_t: jax.Array, t: jax.Array) -> Float[Array, "b H a"]:
        """v(x_t, t) of the action expert reading a `prefix_cache`."""
        kv_cache, key_readable, pos1 = cache
        b, s0 = key_readable.shape
        H = self.config.action_horizon
        suffix_mask = jnp.concatenate(
            [jnp.broadcast_to(key_readable[:, None, :], (b, H, s0)), jnp.ones((b, H, H), bool)], axis=2
        )
        tokens, cond = self.embed_suffix(x_t, t)
        _, out, _ = self.llm(None, tokens, cond, None, pos1, suffix_mask, kv_cache=kv_cache)
        return self._velocity_out(out)

    def sample_actions(
        self,
        rng: jax.Array,
        observation: Observation,
        num_steps: int | None = None,
        noise: jax.Array | None = None,
    ) -> Float[Array, "b H a"]:
        """Euler-integrate from noise (t = 1) to actions (t = 0), the prefix run once into a KV cache."""
        cfg = self.config
        num_steps = num_steps or cfg.num_sample_steps
        cache = self.prefix_cache(observation)
        b = cache[1].shape[0]
        if noise is None:
            noise = jax.random.normal(rng, (b, cfg.action_horizon, cfg.action_dim))
        dt = -1.0 / num_steps

        def step(i, x_t):
            t = jnp.full((b,), 1.0 + i * dt, jnp.float32)
            return x_t + dt * self.suffix_velocity(cache, x_t, t)

        return jax.lax.fori_loop(0, num_steps, step, noise.astype(jnp.float32))


def param_counts(model_or_state) -> dict[str, int]:
    """Parameter counts per subtree (works on an `nnx.eval_shape`d model: nothing is allocated)."""
    state = nnx.state(model_or_state, nnx.Param) if isinstance(model_or_state, nnx.Module) else model_or_state
    counts: dict[str, int] = {}
    for path, leaf in nnx.to_flat_state(state):
        size = math.prod((leaf.get_value() if isinstance(leaf, nnx.Variable) else leaf).shape)
        top = path[0] if path[0] != "llm" else f"llm/{_expert_of(path)}"
        counts[top] = counts.get(top, 0) + size
    counts["total"] = sum(counts.values())
    return counts


def _expert_of(path) -> str:
    name = str(path[1])
    if name in ("layers1", "final_norm1_kernel", "final_norm1_bias"):
        return "expert1"
    return "expert0"
