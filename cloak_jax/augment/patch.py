"""Pixel mask -> ViT patch mask by majority vote (paper, "Masked attention in the vision encoder").

A P x P patch is masked when MORE than half of its pixels are masked (2 * count > P * P): with
P = 14, 98 of 196 pixels is unmasked and 99 is masked. Patches are flattened row-major, the
order of the ViT's patch tokens: index = patch_row * (W / P) + patch_col; 224 / 14 gives 256.

Letterbox padding. openpi letterboxes DROID's 180 x 320 wrist frames to 224 x 224
(`resize_with_pad`): 126 image rows with 49 rows of black padding top and bottom, and pi0.5
sees the padding patches as ordinary, unmasked black tokens. Padding carries no embodiment, but
with 49 rows and P = 14 the patch rows 3 and 12 are half padding (7 rows) and half image: under
a plain vote over all 196 pixels a patch of row 12 — where the gripper enters the view — could
never be masked (at most 98 masked pixels), so the gripper would stay visible there. Give
`pad_rows=(top, bottom)` (`letterbox_pad_rows`) and the padding is left out of the vote (default
`pad_policy="exclude"`): a patch is masked when more than half of its *image* pixels are, and a
patch of padding only stays unmasked, the token set the pretrained encoder was trained on.
`pad_policy="masked"` instead counts padding pixels as masked (padding-only patches masked too).
"""

from __future__ import annotations

import einops
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool

from cloak_jax.augment import checks
from cloak_jax.letterbox import letterbox_geometry


def letterbox_pad_rows(src_hw: tuple[int, int], dst_hw: tuple[int, int] = (224, 224)) -> tuple[int, int]:
    """(top, bottom) padding rows of openpi's `resize_with_pad` from `src_hw` to `dst_hw`
    (`cloak_jax.letterbox.letterbox_geometry`).

    DROID wrist 180 x 320 -> 224 x 224: (49, 49). Only wide images (padding rows) are supported.
    """
    g = letterbox_geometry(*src_hw, *dst_hw)
    if g.resized_hw[1] != dst_hw[1]:
        raise ValueError(f"{src_hw} -> {dst_hw} pads columns, not rows; only padding rows is supported")
    return g.pad_top, dst_hw[0] - g.pad_top - g.resized_hw[0]


def patch_mask(
    mask: Bool[Array, "*b h w"],
    patch_size: int,
    *,
    pad_rows: tuple[int, int] = (0, 0),
    pad_policy: str = "exclude",
) -> Bool[Array, "*b n_patches"]:
    """Majority-vote `mask` [..., H, W] bool down to the P x P patch grid, flattened row-major.

    patch_size: P in px; it must divide H and W. pad_rows: (top, bottom) rows of letterbox
    padding (`letterbox_pad_rows`); pad_policy: "exclude" leaves them out of the vote (a patch is
    masked when more than half of its image pixels are; padding-only patches never), "masked"
    counts them as masked pixels (module docstring). Returns [..., (H / P) * (W / P)] bool,
    True = masked patch.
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
    top, bottom = checks.check_pad_rows(pad_rows, h, keep_image_rows=False)
    if pad_policy not in ("exclude", "masked"):
        raise ValueError(f"pad_policy must be 'exclude' (padding left out of the vote) or 'masked', got {pad_policy!r}")

    rows = np.arange(h)
    pad = ((rows < top) | (rows >= h - bottom))[:, None] & np.ones((1, w), bool)  # [h, w], static
    mask = jnp.asarray(mask)

    def count(m):
        return einops.reduce(m, "... (hp p) (wp q) -> ... (hp wp)", "sum", p=patch_size, q=patch_size)

    if pad_policy == "masked":
        counts = count((mask | pad).astype(jnp.int32))
        voters = patch_size * patch_size
    else:
        counts = count((mask & ~pad).astype(jnp.int32))
        voters = count((~pad).astype(np.int32))  # image pixels per patch [n_patches] (numpy, static)
    assert counts.shape == (*mask.shape[:-2], (h // patch_size) * (w // patch_size))
    return 2 * counts > voters  # strictly more than half of the voting pixels (none: unmasked)
