"""Small pure building blocks shared by the ViT and the Gemma backbone: init, norms, RoPE, scan.

Stacked layers: every per-layer weight is one `nnx.Param` with a leading layer axis (openpi's
`nn.scan` layout: 27 for SigLIP, 18 for Gemma), and `scan_layers` runs a pure per-layer function
over them with `jax.lax.scan`, optionally rematerialized. One compiled layer body per encoder
keeps compile time and `jax.eval_shape` fast at pi05 size.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx


def lecun(key: jax.Array, shape: Sequence[int], in_axis, out_axis, stacked: bool) -> jax.Array:
    """LeCun-normal (truncated) init; a leading layer axis, if `stacked`, is a batch axis."""
    init = jax.nn.initializers.variance_scaling(
        1.0, "fan_in", "truncated_normal", in_axis=in_axis, out_axis=out_axis, batch_axis=(0,) if stacked else ()
    )
    return init(key, tuple(shape), jnp.float32)


def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float = 1e-6) -> jax.Array:
    """LayerNorm over the last axis, statistics in float32, output in x's dtype."""
    xf = x.astype(jnp.float32)
    mean = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
    y = (xf - mean) * jax.lax.rsqrt(var + eps) * scale + bias
    return y.astype(x.dtype)


def rms_normalize(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """x / rms(x) in float32 (Gemma's RMSNorm without its scale)."""
    xf = x.astype(jnp.float32)
    return xf * jax.lax.rsqrt(jnp.mean(jnp.square(xf), axis=-1, keepdims=True) + eps)


def apply_rope(x: jax.Array, positions: jax.Array, max_wavelength: float) -> jax.Array:
    """Rotary embedding, openpi/Gemma convention (split halves), computed in float32.

    x: [b, t, heads, h]; positions: int [b, t].
    """
    h = x.shape[-1]
    freq_exponents = (2.0 / h) * jnp.arange(h // 2, dtype=jnp.float32)
    timescale = max_wavelength**freq_exponents
    radians = positions[..., None].astype(jnp.float32) / timescale  # [b, t, h/2]
    radians = radians[..., None, :]  # [b, t, 1, h/2]
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


def posemb_sincos(t: jax.Array, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> jax.Array:
    """Sine-cosine embedding of flow-matching time t in [0, 1] (openpi's periods). t: [b] -> [b, dim]."""
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    arg = t[:, None].astype(jnp.float32) * (2 * jnp.pi / period)[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def params_of(module: nnx.Module, names: Sequence[str]) -> dict[str, jax.Array]:
    """The arrays of `module`'s named Params, as a plain dict (for scan / pure functions)."""
    return {n: getattr(module, n)[...] for n in names}


def scan_layers(body: Callable, carry, xs, remat: bool):
    """lax.scan of body(carry, xs_layer) -> (carry, ys_layer) over the leading layer axis of xs."""
    if remat:
        # Save nothing inside a layer: activations are recomputed in the backward pass.
        body = jax.checkpoint(body, prevent_cse=False, policy=jax.checkpoint_policies.nothing_saveable)
    return jax.lax.scan(body, carry, xs)
