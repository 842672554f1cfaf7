"""Thin host-side input checks. They read only shapes and dtypes, which are known while jax
traces, so they run once per trace (also inside jit and vmap) and cost nothing per call."""

from __future__ import annotations

import numpy as np

from cloak_jax.augment.config import AugmentConfig


def _dtype(x) -> np.dtype:
    return np.dtype(x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype)


def _shape(x) -> tuple[int, ...]:
    return tuple(x.shape if hasattr(x, "shape") else np.shape(x))


def check_mask(mask, name: str = "mask", *, batched: bool = False) -> None:
    """`mask` must be a bool array of shape [H, W] ([B, H, W] if `batched`)."""
    ndim = 3 if batched else 2
    axes = "[B, H, W]" if batched else "[H, W]"
    if _dtype(mask) != np.bool_:
        raise TypeError(
            f"{name} must be a bool array {axes}, got dtype {_dtype(mask)}; convert it explicitly "
            f"(e.g. {name} > 0) so that a 0/255 or float mask is not misread"
        )
    if len(_shape(mask)) != ndim:
        raise ValueError(f"{name} must have shape {axes}, got {_shape(mask)}")


def check_image_mask(image, mask, *, batched: bool = False) -> None:
    """`image` [H, W, C] numeric and `mask` [H, W] bool with the same H, W (with a leading B)."""
    check_mask(mask, batched=batched)
    ndim = 4 if batched else 3
    axes = "[B, H, W, C]" if batched else "[H, W, C]"
    if len(_shape(image)) != ndim:
        raise ValueError(f"image must have shape {axes}, got {_shape(image)}")
    if not (np.issubdtype(_dtype(image), np.number)):
        raise TypeError(f"image must be numeric (uint8 or float), got dtype {_dtype(image)}")
    if _shape(image)[: ndim - 1] != _shape(mask):
        raise ValueError(
            f"image {_shape(image)} and mask {_shape(mask)} disagree: the mask must be the "
            f"image's {'[B, H, W]' if batched else '[H, W]'}"
        )


def check_config(config) -> None:
    if not isinstance(config, AugmentConfig):
        raise TypeError(f"config must be an AugmentConfig, got {type(config).__name__}")


def check_batch(keys, n: int) -> None:
    """One PRNG key per example: typed keys [B] or raw uint32 keys [B, 2]."""
    shape = _shape(keys)
    if len(shape) == 0 or shape[0] != n:
        raise ValueError(f"need one PRNG key per example: {n} examples, keys of shape {shape}")


def check_pad_rows(pad_rows, h: int, *, keep_image_rows: bool) -> tuple[int, int]:
    """(top, bottom) letterbox padding rows of an H-row frame: two ints >= 0 summing to <= H
    (< H when `keep_image_rows`: something must be left to work on). Returns them."""
    top, bottom = pad_rows
    limit_ok = top + bottom < h if keep_image_rows else top + bottom <= h
    if not (isinstance(top, int) and isinstance(bottom, int) and top >= 0 and bottom >= 0 and limit_ok):
        raise ValueError(f"pad_rows must be two ints >= 0 summing to {'<' if keep_image_rows else '<='} H = {h}, "
                         f"got {pad_rows!r}")
    return top, bottom
