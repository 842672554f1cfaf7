"""openpi's pi0.5 training-time image augmentation, as pure jitted JAX (no augmax dependency).

openpi augments every camera while fine-tuning (`openpi.models.model.preprocess_observation`,
train=True), one draw per image:

  non-wrist cameras  random crop to 95 % of the width and height, resized back to the full size,
                     then a rotation by U(-5, 5) degrees about the centre (zeros outside)
  every camera       colour jitter: brightness x U(0.7, 1.3), contrast U(0.6, 1.4) about the
                     image's mean grey, saturation U(0.5, 1.5) about each pixel's luma

The wrist camera gets the colour jitter only: a geometric transform would move the end-effector
away from the rendered mask and the patch mask voted from it. Here the crop, resize and rotation
are one bilinear resampling (zeros outside the image), and the jitter is applied in
the fixed order brightness, contrast, saturation, each followed by a clip to [0, 1]; the ranges are
openpi's, the exact interpolation and jitter order are ours.

Images are float in [-1, 1] (the model's input range), [b, h, w, 3]; keys are explicit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

LUMA = (0.299, 0.587, 0.114)  # ITU-R 601 grey (the saturation and contrast reference)


@dataclasses.dataclass(frozen=True)
class ImageAugmentConfig:
    """openpi's ranges (defaults). crop: kept share of each side; rotate_deg: max |angle|;
    brightness / contrast / saturation: factor = 1 + U(-x, x)."""

    crop: float = 0.95
    rotate_deg: float = 5.0
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.5

    def __post_init__(self):
        if not 0.0 < self.crop <= 1.0:
            raise ValueError(f"ImageAugmentConfig.crop must be in (0, 1], got {self.crop}")
        for f in ("rotate_deg", "brightness", "contrast", "saturation"):
            if getattr(self, f) < 0:
                raise ValueError(f"ImageAugmentConfig.{f} must be >= 0, got {getattr(self, f)}")
        for f in ("brightness", "contrast", "saturation"):
            if getattr(self, f) >= 1.0:
                raise ValueError(f"ImageAugmentConfig.{f} = {getattr(self, f)} would allow a factor <= 0; keep it < 1")


def crop_rotate(key: jax.Array, image: Float[Array, "h w c"], crop: float = 0.95,
                rotate_deg: float = 5.0) -> Float[Array, "h w c"]:
    """One image: a random crop of int(crop h) x int(crop w) at a uniform offset, resized back to
    h x w, rotated by U(-rotate_deg, rotate_deg) about the centre (`resample_crop_rotate`)."""
    h, w = image.shape[:2]
    ch, cw = int(h * crop), int(w * crop)
    k_y, k_x, k_a = jax.random.split(key, 3)
    oy = jax.random.randint(k_y, (), 0, h - ch + 1)
    ox = jax.random.randint(k_x, (), 0, w - cw + 1)
    deg = jax.random.uniform(k_a, (), minval=-rotate_deg, maxval=rotate_deg)
    return resample_crop_rotate(image, oy, ox, (ch, cw), deg)


def resample_crop_rotate(image: Float[Array, "h w c"], oy, ox, crop_hw: tuple[int, int],
                         deg) -> Float[Array, "h w c"]:
    """The crop rows oy .. oy + ch, cols ox .. ox + cw, resized to h x w (pixel centres at
    integer + 0.5, as cv2.resize), then rotated by `deg` degrees counter-clockwise about
    ((w - 1) / 2, (h - 1) / 2) (cv2.getRotationMatrix2D's sense): one bilinear resampling,
    zeros where the source is outside the image (near the crop's edge the pixels just outside
    the crop are read, where cv2.resize of the cut-out crop would repeat its edge)."""
    h, w = image.shape[:2]
    ch, cw = crop_hw
    a = -jnp.deg2rad(jnp.asarray(deg, jnp.float32))  # image rows point down: counter-clockwise is -a here
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    # output pixel -> the resized crop before the rotation (the inverse rotation about the centre) ...
    ry = cy + jnp.cos(a) * (ys - cy) - jnp.sin(a) * (xs - cx)
    rx = cx + jnp.sin(a) * (ys - cy) + jnp.cos(a) * (xs - cx)
    # ... -> the crop -> the source image
    sy = (ry + 0.5) * (ch / h) - 0.5 + jnp.asarray(oy, jnp.float32)
    sx = (rx + 0.5) * (cw / w) - 0.5 + jnp.asarray(ox, jnp.float32)
    return _bilinear(image, sy, sx)


def _bilinear(image: Float[Array, "h w c"], sy: Float[Array, "h w"], sx: Float[Array, "h w"]) -> Float[Array, "h w c"]:
    """image sampled at (sy, sx) (pixel indices), bilinear, zero outside; the four taps are
    gathered with every channel at once (map_coordinates per channel is ~5x slower on CPU)."""
    h, w, c = image.shape
    y0, x0 = jnp.floor(sy), jnp.floor(sx)
    fy, fx = (sy - y0)[..., None], (sx - x0)[..., None]
    flat = image.reshape(h * w, c)
    y0, x0 = y0.astype(jnp.int32), x0.astype(jnp.int32)

    def tap(yy, xx):
        inside = ((yy >= 0) & (yy < h) & (xx >= 0) & (xx < w))[..., None]
        v = flat[jnp.clip(yy, 0, h - 1) * w + jnp.clip(xx, 0, w - 1)]
        return jnp.where(inside, v, 0.0)

    return ((1 - fy) * ((1 - fx) * tap(y0, x0) + fx * tap(y0, x0 + 1))
            + fy * ((1 - fx) * tap(y0 + 1, x0) + fx * tap(y0 + 1, x0 + 1)))


def color_jitter(key: jax.Array, image: Float[Array, "h w 3"], brightness: float = 0.3, contrast: float = 0.4,
                 saturation: float = 0.5) -> Float[Array, "h w 3"]:
    """One image in [0, 1]: brightness, then contrast, then saturation, each by a factor
    1 + U(-x, x) and clipped to [0, 1]."""
    kb, kc, ks = jax.random.split(key, 3)
    f = lambda k, x: 1.0 + jax.random.uniform(k, (), minval=-x, maxval=x)  # noqa: E731
    luma = jnp.asarray(LUMA, image.dtype)
    img = jnp.clip(image * f(kb, brightness), 0.0, 1.0)
    grey = jnp.mean(img @ luma)
    img = jnp.clip((img - grey) * f(kc, contrast) + grey, 0.0, 1.0)
    y = (img @ luma)[..., None]
    return jnp.clip((img - y) * f(ks, saturation) + y, 0.0, 1.0)


def augment_images(key: jax.Array, images: dict[str, Float[Array, "b h w 3"]],
                   config: ImageAugmentConfig = ImageAugmentConfig(),
                   geometric: tuple[str, ...] | None = None) -> dict[str, Float[Array, "b h w 3"]]:
    """openpi's augmentation of a batch of cameras in [-1, 1] (module docstring): independent
    draws per camera and per sample. geometric: the cameras that also get crop + rotation
    (default: every camera whose name does not contain "wrist", as openpi decides)."""
    out = {}
    for i, (name, x) in enumerate(sorted(images.items())):
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"camera {name!r}: images must be [b, h, w, 3], got {x.shape}")
        geo = ("wrist" not in name) if geometric is None else (name in geometric)
        keys = jax.random.split(jax.random.fold_in(key, i), x.shape[0])

        def one(k, img, geo=geo):
            k_geo, k_col = jax.random.split(k)
            img = img / 2.0 + 0.5
            if geo:
                img = crop_rotate(k_geo, img, config.crop, config.rotate_deg)
            img = color_jitter(k_col, img, config.brightness, config.contrast, config.saturation)
            return img * 2.0 - 1.0

        out[name] = jax.vmap(one)(keys, x)
    return out
