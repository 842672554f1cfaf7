"""Pixel mask -> ViT patch mask by majority vote (paper, "Masked attention in the vision encoder").

A P x P patch is masked when MORE than half of its pixels are masked (2 * count > P * P): with
P = 14, 98 of 196 pixels is unmasked and 99 is masked. Patches are flattened row-major, the
order of the ViT's patch tokens: index = patch_row * (W / P) + patch_col; 224 / 14 gives 256.

Letterbox padding. openpi letterboxes DROID's 180 x 320 wrist frames to 224 x 224
(`resize_with_pad`): 126 image rows with 49 rows of black padding top and bottom, and pi0.5
sees the padding patches as ordinary, unmasked black tokens. By default `patch_mask` does the
same: padding carries no embodiment, so it cannot leak the source gripper (the only thing Cloak
masks), and keeping the padding tokens unmasked keeps the token set the pretrained encoder was
trained on. `masked_pad_rows=(top, bottom)` instead counts those rows as masked pixels in the
vote; with 49 rows and P = 14, patch rows 0-2 and 13-15 are then masked, while rows 3 and 12
(7 padding rows = 98 of 196 pixels) are masked only if one more pixel of them is.
"""

from __future__ import annotations

import einops
import jax.numpy as jnp
from jaxtyping import Array, Bool

from cloak_jax.augment import checks


def letterbox_pad_rows(src_hw: tuple[int, int], dst_hw: tuple[int, int] = (224, 224)) -> tuple[int, int]:
    """(top, bottom) padding rows of openpi's `resize_with_pad` from `src_hw` to `dst_hw`.

    DROID wrist 180 x 320 -> 224 x 224: (49, 49). Only wide images (padding rows) are supported.
    """
    (src_h, src_w), (dst_h, dst_w) = src_hw, dst_hw
    ratio = max(src_w / dst_w, src_h / dst_h)
    resized_h, resized_w = int(src_h / ratio), int(src_w / ratio)
    if resized_w != dst_w:
        raise ValueError(f"{src_hw} -> {dst_hw} pads columns, not rows; only padding rows is supported")
    top, remainder = divmod(dst_h - resized_h, 2)
    return top, top + remainder


def patch_mask(
    mask: Bool[Array, "*b h w"],
    patch_size: int,
    *,
    masked_pad_rows: tuple[int, int] = (0, 0),
) -> Bool[Array, "*b n_patches"]:
    """Majority-vote `mask` [..., H, W] bool down to the P x P patch grid, flattened row-major.

    patch_size: P in px; it must divide H and W. masked_pad_rows: (top, bottom) rows of
    letterbox padding to count as masked pixels; default (0, 0) feeds padding unmasked like
    openpi (module docstring). Returns [..., (H / P) * (W / P)] bool, True = masked patch.
    """
    if not (hasattr(mask, "dtype") and mask.dtype == bool):
        raise TypeError(f"mask must be a bool array [..., H, W], got dtype {getattr(mask, 'dtype', type(mask))}")
    if mask.ndim < 2:
        raise ValueError(f"mask must have shape [..., H, W], got {mask.shape}")
    h, w = mask.shape[-2:]
    if not (isinstance(patch_size, int) and patch_size > 0):
        raise ValueError(f"patch_size must be a positive int, got {patch_size!r}")
    if h % patch_size or w % patch_size:
        raise ValueError(f"patch_size {patch_size} must divide the mask's H x W = {h} x {w}")
    top, bottom = masked_pad_rows
    if not (isinstance(top, int) and isinstance(bottom, int) and top >= 0 and bottom >= 0 and top + bottom <= h):
        raise ValueError(f"masked_pad_rows must be two ints >= 0 summing to <= H = {h}, got {masked_pad_rows!r}")

    mask = jnp.asarray(mask)
    if top or bottom:
        rows = jnp.arange(h)
        mask = mask | ((rows < top) | (rows >= h - bottom))[:, None]
    counts = einops.reduce(
        mask.astype(jnp.int32), "... (hp p) (wp q) -> ... (hp wp)", "sum", p=patch_size, q=patch_size
    )
    assert counts.shape == (*mask.shape[:-2], (h // patch_size) * (w // patch_size))
    return 2 * counts > patch_size * patch_size  # strictly more than half
