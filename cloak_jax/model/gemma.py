"""Gemma-style decoder with two weight sets sharing every layer's attention (pi0's mixture).

Expert 0 (the VLM, e.g. gemma_2b) processes prefix tokens (image patches + prompt); expert 1 (the
action expert, e.g. gemma_300m) processes suffix tokens (noisy actions). In each layer every
expert projects its own tokens to q, k, v with its own weights; one attention runs over the
concatenated sequence; each expert then applies its own output projection and GeGLU MLP.

Per layer, per expert (openpi `gemma.py`):
  h, gate = norm(x)               RMSNorm (1 + scale) for expert 0;
                                  adaRMSNorm for expert 1: [scale|shift|gate] = Dense(cond)
  q = h Wq; k, v = h Wkv          multi-query (kv heads = 1), RoPE (fp32) on q and k, q *= h^-0.5
  x = x + gate * attn(...) Wo      gate = 1 for expert 0
  h, gate = norm(x); x = x + gate * (gelu(h W0) * (h W1)) Wlin

Param layout = openpi's stacked layout (layer axis L first), so weights map 1:1:
  q [L, n, D, h] ("BTD,NDH->BTNH"), kv [L, 2, k, D, h] (index 0 = K, 1 = V),
  attn_out [L, n, h, D], gating [L, 2, D, F] (index 0 -> gelu), linear [L, F, D].
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from cloak_jax.model.attention import attention
from cloak_jax.model.config import GemmaConfig, ModelConfig
from cloak_jax.model.layers import apply_rope, lecun, params_of, rms_normalize, scan_layers

_SHARED = ("q", "kv", "attn_out", "gating", "linear")
EXPERT0_PARAMS = ("attn_norm", "ffw_norm") + _SHARED
EXPERT1_PARAMS = ("attn_norm_kernel", "attn_norm_bias", "ffw_norm_kernel", "ffw_norm_bias") + _SHARED


class GemmaLayers(nnx.Module):
    """One expert's weights for all layers, stacked on a leading layer axis."""

    def __init__(self, cfg: GemmaConfig, adaptive: bool, *, rngs: nnx.Rngs):
        L, D, n, k, h, F = cfg.depth, cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, cfg.mlp_dim
        key = rngs.params
        for norm in ("attn_norm", "ffw_norm"):
            if adaptive:  # adaRMSNorm: zero-init Dense so it starts as plain RMSNorm with gate 0
                setattr(self, f"{norm}_kernel", nnx.Param(jnp.zeros((L, D, 3 * D))))
                setattr(self, f"{norm}_bias", nnx.Param(jnp.zeros((L, 3 * D))))
            else:  # Gemma RMSNorm scale, applied as (1 + scale)
                setattr(self, norm, nnx.Param(jnp.zeros((L, D))))
        self.q = nnx.Param(lecun(key(), (L, n, D, h), 2, (1, 3), stacked=True))
        self.kv = nnx.Param(lecun(key(), (L, 2, k, D, h), 3, (1, 2, 4), stacked=True))
        self.attn_out = nnx.Param(lecun(key(), (L, n, h, D), (1, 2), 3, stacked=True))
        self.gating = nnx.Param(lecun(key(), (L, 2, D, F), 2, (1, 3), stacked=True))
        self.linear = nnx.Param(lecun(key(), (L, F, D), 1, 2, stacked=True))


def _norm(p: dict, name: str, x: jax.Array, cond: jax.Array | None):
    """(normed x in x.dtype, gate or None). cond: [b, D] (adaRMSNorm) or None (RMSNorm)."""
    normed = rms_normalize(x)
    if cond is None:
        return (normed * (1.0 + p[name])).astype(x.dtype), None
    mod = cond @ p[f"{name}_kernel"].astype(cond.dtype) + p[f"{name}_bias"].astype(cond.dtype)
    scale, shift, gate = jnp.split(mod[:, None, :], 3, axis=-1)
    return (normed * (1.0 + scale) + shift).astype(x.dtype), gate


def _residual(x, y, gate):
    return x + y if gate is None else x + y * gate


def _layer(ps, xs, conds, positions, mask, cache_kv, rope_wavelength):
    """One decoder layer over the experts whose tokens are present (xs[i] may be None).

    ps/xs/conds/positions: per-expert params / [b, t_i, D_i] / cond or None / int [b, t_i].
    cache_kv: (k, v) [b, s0, k, h] of earlier tokens (prefix KV cache) or None.
    mask: bool [b, sum t_i, s0 + sum t_i], queries and keys in expert order after the cache.
    Returns the new xs and this layer's (k, v) of the present tokens.
    """
    qs, ks, vs, gates = [], [], [], []
    for p, x, cond, pos in zip(ps, xs, conds, positions):
        if x is None:
            gates.append(None)
            continue
        dt = x.dtype
        h, gate = _norm(p, "attn_norm", x, cond)
        gates.append(gate)
        q = jnp.einsum("btd,ndh->btnh", h, p["q"].astype(dt))
        k, v = jnp.einsum("bsd,ckdh->cbskh", h, p["kv"].astype(dt))
        q = apply_rope(q, pos, rope_wavelength)
        k = apply_rope(k, pos, rope_wavelength)
        qs.append(q * jnp.asarray(q.shape[-1] ** -0.5, dt))
        ks.append(k)
        vs.append(v)
    new_k, new_v = jnp.concatenate(ks, axis=1), jnp.concatenate(vs, axis=1)
    k_all, v_all = new_k, new_v
    if cache_kv is not None:
        k_all = jnp.concatenate([cache_kv[0].astype(new_k.dtype), new_k], axis=1)
        v_all = jnp.concatenate([cache_kv[1].astype(new_v.dtype), new_v], axis=1)
    out = attention(jnp.concatenate(qs, axis=1), k_all, v_all, mask)

    new_xs, start = [], 0
    for p, x, cond, gate in zip(ps, xs, conds, gates):
        if x is None:
            new_xs.append(None)
            continue
        dt, t = x.dtype, x.shape[1]
        y = jnp.einsum("btnh,nhd->btd", out[:, start : start + t].astype(dt), p["attn_out"].astype(dt))
        start += t
        x = _residual(x, y, gate)
        h, gate = _norm(p, "ffw_norm", x, cond)
        w = p["gating"].astype(dt)
        hidden = jax.nn.gelu(h @ w[0], approximate=True) * (h @ w[1])
        x = _residual(x, hidden @ p["linear"].astype(dt), gate)
        new_xs.append(x)
    return new_xs, (new_k, new_v)


class Gemma(nnx.Module):
    """Both experts: token embedding (expert 0 only), stacked layers, final norms."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        D0, D1 = cfg.llm.width, cfg.expert.width
        # std 1/sqrt(D0), so that embeddings * sqrt(D0) (Gemma's input scaling) have unit scale.
        self.embedding = nnx.Param(jax.random.normal(rngs.params(), (cfg.vocab_size, D0)) * D0**-0.5)
        self.layers0 = GemmaLayers(cfg.llm, adaptive=False, rngs=rngs)
        self.layers1 = GemmaLayers(cfg.expert, adaptive=True, rngs=rngs)
        self.final_norm = nnx.Param(jnp.zeros((D0,)))
        self.final_norm1_kernel = nnx.Param(jnp.zeros((D1, 3 * D1)))
        self.final_norm1_bias = nnx.Param(jnp.zeros((3 * D1,)))

    def embed(self, tokens: jax.Array) -> jax.Array:
        """int [b, l] -> [b, l, D0] scaled by sqrt(D0), in the compute dtype."""
        x = jnp.take(self.embedding[...], tokens, axis=0)
        return (x * math.sqrt(self.cfg.llm.width)).astype(self.cfg.dtype)

    def __call__(self, x0, x1, cond, positions0, positions1, mask, kv_cache=None, return_kv=False):
        """Run all layers.

        x0: prefix tokens [b, t0, D0] or None; x1: suffix tokens [b, t1, D1] or None;
        cond: adaRMSNorm condition [b, D1] (needed with x1); kv_cache: stacked (k, v)
        [L, b, s0, k, h] from a prefix-only call, or None.
        Returns (final-normed x0 or None, final-normed x1 or None, stacked (k, v) of this
        call's tokens if return_kv else None).
        """
        cfg = self.cfg
        ps = (params_of(self.layers0, EXPERT0_PARAMS), params_of(self.layers1, EXPERT1_PARAMS))
        conds = (None, cond)
        positions = (positions0, positions1)

        def body(carry, layer):
            p0, p1, cache = layer
            xs, kv = _layer((p0, p1), carry, conds, positions, mask, cache, cfg.rope_max_wavelength)
            return tuple(xs), (kv if return_kv else None)

        (x0, x1), kv = scan_layers(body, (x0, x1), (ps[0], ps[1], kv_cache), cfg.remat)
        if x0 is not None:
            x0 = (rms_normalize(x0) * (1.0 + self.final_norm[...])).astype(x0.dtype)
        if x1 is not None:
            p = {"final_kernel": self.final_norm1_kernel[...], "final_bias": self.final_norm1_bias[...]}
            x1, _ = _norm(p, "final", x1, cond)  # the final norm's gate is discarded (openpi)
        return x0, x1, kv
