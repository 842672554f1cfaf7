"""SigLIP-style ViT with Cloak's patch mask as an attention bias in every layer.

Architecture (big_vision / openpi `siglip.py`, So400m/14 at pi05 size): 14x14 patch embedding
(conv, stride 14), learned position embeddings (or fixed 2D sine-cosine ones: `ViTConfig.posemb`),
pre-LayerNorm blocks (MHA with biases, GELU MLP), final LayerNorm, no pooling, a Dense head to the
backbone width.

Masking: `patch_mask[b, p]` True = masked. Every block's attention reads only unmasked keys
(`attention.attention`). A masked patch's pixels enter only its own token (patch embedding,
LayerNorm and MLP are per token), and no other token reads it, so the outputs of all unmasked
tokens are exactly independent of masked pixels.

Param layout = openpi's (leading layer axis L on block params), so weights map 1:1:
  patch_kernel [P, P, 3, D] (HWIO), pos_embedding [1, p, D],
  blocks.q|k|v_kernel [L, D, n, h], blocks.out_kernel [L, n, h, D], blocks.mlp0_kernel [L, D, F] ...
"""

from __future__ import annotations

import einops
import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float

from cloak_jax.model.attention import attention
from cloak_jax.model.config import ViTConfig
from cloak_jax.model.layers import layer_norm, lecun, params_of, scan_layers

BLOCK_PARAMS = (
    "ln0_scale", "ln0_bias",
    "q_kernel", "q_bias", "k_kernel", "k_bias", "v_kernel", "v_bias", "out_kernel", "out_bias",
    "ln1_scale", "ln1_bias",
    "mlp0_kernel", "mlp0_bias", "mlp1_kernel", "mlp1_bias",
)  # fmt: skip


class ViTBlocks(nnx.Module):
    """All encoder blocks' weights, stacked on a leading layer axis."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        L, D, n, h, F = cfg.depth, cfg.width, cfg.num_heads, cfg.head_dim, cfg.mlp_dim
        key = rngs.params
        self.ln0_scale = nnx.Param(jnp.ones((L, D)))
        self.ln0_bias = nnx.Param(jnp.zeros((L, D)))
        for name in ("q", "k", "v"):
            setattr(self, f"{name}_kernel", nnx.Param(lecun(key(), (L, D, n, h), 1, (2, 3), stacked=True)))
            setattr(self, f"{name}_bias", nnx.Param(jnp.zeros((L, n, h))))
        self.out_kernel = nnx.Param(lecun(key(), (L, n, h, D), (1, 2), 3, stacked=True))
        self.out_bias = nnx.Param(jnp.zeros((L, D)))
        self.ln1_scale = nnx.Param(jnp.ones((L, D)))
        self.ln1_bias = nnx.Param(jnp.zeros((L, D)))
        self.mlp0_kernel = nnx.Param(lecun(key(), (L, D, F), 1, 2, stacked=True))
        self.mlp0_bias = nnx.Param(jnp.zeros((L, F)))
        self.mlp1_kernel = nnx.Param(lecun(key(), (L, F, D), 1, 2, stacked=True))
        self.mlp1_bias = nnx.Param(jnp.zeros((L, D)))


def _block(p: dict, x: jax.Array, mask: jax.Array | None) -> jax.Array:
    """One pre-LN encoder block on x [b, p, D] (compute dtype = x.dtype)."""
    dt = x.dtype
    c = lambda name: p[name].astype(dt)  # noqa: E731
    y = layer_norm(x, p["ln0_scale"], p["ln0_bias"])
    q = jnp.einsum("btd,dnh->btnh", y, c("q_kernel")) + c("q_bias")
    k = jnp.einsum("btd,dnh->btnh", y, c("k_kernel")) + c("k_bias")
    v = jnp.einsum("btd,dnh->btnh", y, c("v_kernel")) + c("v_bias")
    q = q * jnp.asarray(q.shape[-1] ** -0.5, dt)
    a = attention(q, k, v, mask)
    x = x + jnp.einsum("btnh,nhd->btd", a, c("out_kernel")) + c("out_bias")
    y = layer_norm(x, p["ln1_scale"], p["ln1_bias"])
    y = jax.nn.gelu(jnp.einsum("btd,df->btf", y, c("mlp0_kernel")) + c("mlp0_bias"), approximate=True)
    return x + jnp.einsum("btf,fd->btd", y, c("mlp1_kernel")) + c("mlp1_bias")


def posemb_sincos2d(grid: int, width: int, temperature: float = 10_000.0) -> Float[Array, "1 p width"]:
    """Fixed 2D sine-cosine position embeddings of a `grid` x `grid` patch grid (patches row-major).

    A quarter of the channels each: sin and cos of the column, then of the row, at `width / 4`
    frequencies geometric from 1 to 1 / `temperature` (big_vision's `posemb_sincos_2d`). Nearby
    patches get nearby codes, so a readout of position learned at some patches holds at the others.
    """
    if width % 4:
        raise ValueError(f"posemb_sincos2d needs width divisible by 4, got {width}")
    n = width // 4
    omega = 1.0 / temperature ** (jnp.arange(n, dtype=jnp.float32) / max(n - 1, 1))
    row, col = jnp.meshgrid(jnp.arange(grid, dtype=jnp.float32), jnp.arange(grid, dtype=jnp.float32), indexing="ij")
    c = col.reshape(-1)[:, None] * omega[None]
    r = row.reshape(-1)[:, None] * omega[None]
    return jnp.concatenate([jnp.sin(c), jnp.cos(c), jnp.sin(r), jnp.cos(r)], axis=1)[None]


class ViT(nnx.Module):
    """images [b, 224, 224, 3] in [-1, 1] (+ patch mask) -> tokens [b, 256, out_width]."""

    def __init__(self, cfg: ViTConfig, out_width: int, *, dtype, remat: bool, rngs: nnx.Rngs):
        self.cfg, self.dtype, self.remat = cfg, dtype, remat
        P, D = cfg.patch_size, cfg.width
        self.patch_kernel = nnx.Param(lecun(rngs.params(), (P, P, 3, D), (0, 1, 2), 3, stacked=False))
        self.patch_bias = nnx.Param(jnp.zeros((D,)))
        if cfg.posemb == "learn":  # big_vision's "learn" posemb init: normal(stddev = 1/sqrt(width)).
            self.pos_embedding = nnx.Param(jax.random.normal(rngs.params(), (1, cfg.num_patches, D)) * D**-0.5)
        self.blocks = ViTBlocks(cfg, rngs=rngs)
        self.norm_scale = nnx.Param(jnp.ones((D,)))
        self.norm_bias = nnx.Param(jnp.zeros((D,)))
        self.head = nnx.Linear(D, out_width, kernel_init=nnx.initializers.lecun_normal(), rngs=rngs)

    def embed_patches(self, images: Float[Array, "b hh ww 3"]) -> Float[Array, "b p D"]:
        """Conv(P x P, stride P) as a per-patch matmul (patches row-major), plus position embeddings.

        Computed in float32 whatever the model dtype, then cast to it, as openpi's siglip does
        ("do patch extraction and posemb in float32": image, conv and posemb in float32, then
        `x.astype(dtype_mm)`); in bf16 the pixels are not rounded to bf16 before the embedding.
        """
        cfg, f32 = self.cfg, jnp.float32
        patches = einops.rearrange(
            images.astype(f32), "b (gh p) (gw q) c -> b (gh gw) (p q c)", p=cfg.patch_size, q=cfg.patch_size
        )
        kernel = self.patch_kernel[...].reshape(-1, cfg.width).astype(f32)  # HWIO -> [(p q c), D]
        x = patches @ kernel + self.patch_bias[...].astype(f32)
        if cfg.posemb == "learn":
            pos = self.pos_embedding[...].astype(f32)
        else:
            pos = posemb_sincos2d(cfg.grid, cfg.width)
        return (x + pos).astype(self.dtype)

    def __call__(
        self, images: Float[Array, "b hh ww 3"], patch_mask: Bool[Array, "b p"] | None
    ) -> Float[Array, "b p d"]:
        cfg = self.cfg
        b = images.shape[0]
        x = self.embed_patches(images)
        assert x.shape == (b, cfg.num_patches, cfg.width), x.shape

        # Key-only mask [b, 1, s]: every query may read key s iff patch s is not masked.
        mask = None if patch_mask is None else ~patch_mask[:, None, :]

        def body(x, p):
            return _block(p, x, mask), None

        x, _ = scan_layers(body, x, params_of(self.blocks, BLOCK_PARAMS), self.remat)
        x = layer_norm(x, self.norm_scale[...], self.norm_bias[...])
        dt = self.dtype
        return (x @ self.head.kernel[...].astype(dt) + self.head.bias[...].astype(dt)).astype(dt)
