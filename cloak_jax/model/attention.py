"""The one masked-attention kernel, shared by the ViT and the Gemma backbone.

Cloak (paper §4.2): a masked patch keeps its sequence slot but no query reads it. Both encoders
call `attention` with a boolean `mask[b, t, s]` (True = query t may read key s); masked keys get
the finite logit `MASK_VALUE` (openpi's -2.38e38, not -inf, so no inf - inf = NaN).

Exactness: whenever a row has at least one readable key, exp(MASK_VALUE - max) underflows to
exactly 0 in float32, so a masked key's value is multiplied by an exact zero: its content cannot
change any other token's output. A row with NO readable key (every patch of an image masked, a
padded prompt slot) would otherwise get a uniform softmax over the masked keys and read them;
those rows are zeroed instead, so they are finite and independent of the masked content.

Shapes (axis legend): b batch, t queries, s keys, n query heads, k kv heads (n % k == 0),
g = n / k query heads per kv head, h head dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

MASK_VALUE = -2.3819763e38  # finite "minus infinity" for float32 logits


def attention(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s k h"],
    v: Float[Array, "b s k h"],
    mask: Bool[Array, "b t s"] | Bool[Array, "b 1 s"] | None,
) -> Float[Array, "b t n h"]:
    """softmax(q k^T + A) v with A = MASK_VALUE where ~mask. q must already be scaled.

    mask [b, t, s], or [b, 1, s] for a key-only mask shared by all queries (the ViT's: cheaper,
    nothing [t, s]-sized is built). mask=None: every key is readable, no masking work at all.
    Logits and softmax are float32 whatever the input dtype; the output has v's dtype.
    """
    b, t, n, h = q.shape
    nk = k.shape[2]
    assert n % nk == 0 and k.shape == v.shape and k.shape[0] == b and k.shape[3] == h, (q.shape, k.shape)
    q = q.reshape(b, t, nk, n // nk, h)
    logits = jnp.einsum("btkgh,bskh->bkgts", q, k, preferred_element_type=jnp.float32)
    if mask is not None:
        assert mask.shape in ((b, t, k.shape[1]), (b, 1, k.shape[1])), (mask.shape, (b, t, k.shape[1]))
        logits = jnp.where(mask[:, None, None, :, :], logits, MASK_VALUE)  # mask -> [b, 1, 1, t|1, s]
    probs = jax.nn.softmax(logits, axis=-1)
    out = jnp.einsum("bkgts,bskh->btkgh", probs.astype(v.dtype), v).reshape(b, t, n, h)
    if mask is not None:
        # Fully masked rows read nothing: zero them (softmax would be uniform over masked keys).
        # Done on the [b, t, n, h] output, which is smaller than the [b, n, t, s] probabilities.
        row_ok = jnp.any(mask, axis=-1)[:, :, None, None]  # [b, t|1, 1, 1]
        out = jnp.where(row_ok, out, jnp.zeros((), out.dtype))
    return out
