"""On-device wrist masks for training: render, augment, roll-fill, vote (paper §4.1-4.4).

No mask is stored on disk: every step renders each sample's source mask from its gripper state
and its episode's `T_ee_cam`, straight into the letterboxed 224 x 224 frame the ViT sees
(`letterbox_intrinsics`: the exact silhouette at the letterboxed pixel centres), dilated by
`mask_dilate_px` and cut to the image band (letterbox padding is never masked). Augmentation
and roll-fill run on the image band alone (126 x 224 for DROID), then go back into the frame:
fill pixels come from the scene, never from the black padding, capsules anchor on the mask's
boundary inside the view, and roll offsets are fractions of the band. The patch vote leaves the
padding out (`patch_mask(pad_rows=...)`): a patch half padding, half image is masked when more
than half of its image pixels are.

`MaskPipeline` is a host wrapper + traceable call: its constructor loads the embodiments, builds
the (cached) rasterizer and, for the overlap variant, the target masks' SDFs; `__call__` is
traced inside the jitted train step and is the one place the per-sample mask kernels are
vmapped. Axis legend: b batch, h = w = 224 px, n = (224 / 14)^2 = 256 patches, k keyframes.

  input   wrist uint8 [b, h, w, 3] letterboxed; qpos_src float32 [b, 7 + 1] (arm joints, then
          gripper g in [0, 1], !! 0 = OPEN, 1 = CLOSED !!); T_ee_cam float32 [b, 4, 4]
  output  wrist uint8 [b, h, w, 3] (body pixels roll-filled when training), source mask bool
          [b, h, w] (before augmentation), model mask bool [b, h, w] (after), patch mask bool
          [b, n] (True = MASKED, majority vote, `augment.patch_mask`)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt8

from cloak_jax import augment, raster, robots
from cloak_jax.letterbox import letterbox_band, letterbox_geometry, letterbox_intrinsics
from cloak_jax.train.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class WristMasks:
    """What the pipeline gives the model (and tests): see the module docstring for shapes."""

    wrist: UInt8[Array, "b h w 3"]
    source_mask: Bool[Array, "b h w"]
    mask: Bool[Array, "b h w"]
    patch_mask: Bool[Array, "b n"]


jax.tree_util.register_dataclass(WristMasks, data_fields=["wrist", "source_mask", "mask", "patch_mask"],
                                 meta_fields=[])


def _letterboxed_K(emb, src_hw, size: int) -> np.ndarray:
    return np.asarray(letterbox_intrinsics(emb.wrist_camera.K(*src_hw), *src_hw, size, size), np.float32)


class MaskPipeline:
    """Host set-up of one variant's masks; call it (traced) on a batch."""

    def __init__(self, config: TrainConfig, image_size: int = 224, patch_size: int = 14):
        self.variant = config.variant
        self.augment_config = config.augment
        self.size, self.patch_size = int(image_size), int(patch_size)
        self.dilate_px = int(config.mask_dilate_px)
        src_hw = tuple(config.wrist_src_hw)
        geo = letterbox_geometry(*src_hw, self.size, self.size)
        (rh, rw), top, left = geo.resized_hw, geo.pad_top, geo.pad_left
        self.band_rows, self.band_cols = slice(top, top + rh), slice(left, left + rw)  # the image band
        self.pad_rows = augment.letterbox_pad_rows(src_hw, (self.size, self.size))  # wide frames only
        if self.variant == "nomask":
            return
        self.embodiment = robots.load(config.source_embodiment)
        self.n_arm = len(self.embodiment.arm_joints)
        self.renderer = raster.mask_renderer(self.embodiment)
        self.K = _letterboxed_K(self.embodiment, src_hw, self.size)
        self.band = np.asarray(letterbox_band(*src_hw, self.size, self.size))
        self.target_sdfs = None
        if self.variant == "overlap":
            self.target_sdfs = np.stack([self._keyframe_sdfs(robots.load(t), src_hw, config.overlap_keyframes)
                                         for t in config.overlap_targets])  # [targets, k, h, w]

    def _keyframe_sdfs(self, target, src_hw, k: int) -> np.ndarray:
        """SDFs [k, h, w] of the target's own-wrist mask at g = 0 (open) .. 1 (closed), home arm."""
        g = np.linspace(0.0, 1.0, k)
        q = np.asarray(target.qpos(np.tile(target.arm_home(), (k, 1)), g))
        T = np.asarray(target.wrist_camera.T_ee_cam, np.float32)
        m = np.asarray(raster.render_mask(target, q, T, _letterboxed_K(target, src_hw, self.size),
                                          self.size, self.size, self.dilate_px)) & self.band
        return augment.mask_sdfs(m)

    @property
    def qpos_width(self) -> int:
        return self.n_arm + 1

    def source_masks(self, qpos_src: Float[Array, "b na+1"], T_ee_cam: Float[Array, "b 4 4"]) -> Bool[Array, "b h w"]:
        """Rendered source masks (construction step): the end-effector at each sample's state."""
        q = self.embodiment.qpos(qpos_src[:, : self.n_arm], qpos_src[:, self.n_arm])
        m = self.renderer.render(q, T_ee_cam, self.K, self.size, self.size, self.dilate_px)
        return m & self.band

    def __call__(self, key: jax.Array, wrist: UInt8[Array, "b h w 3"], qpos_src: Float[Array, "b na+1"],
                 T_ee_cam: Float[Array, "b 4 4"], *, train: bool) -> WristMasks:
        """Render the source masks, then `from_source` (the whole pipeline of a step)."""
        b = wrist.shape[0]
        if self.variant == "nomask":
            return self.from_source(key, wrist, jnp.zeros((b, self.size, self.size), bool), None, train=train)
        if qpos_src.shape != (b, self.qpos_width):
            raise ValueError(f"qpos_src is {qpos_src.shape}, expected [b, {self.qpos_width}] "
                             f"({self.n_arm} arm joints, then the gripper g in [0, 1])")
        return self.from_source(key, wrist, self.source_masks(qpos_src, T_ee_cam), qpos_src[:, self.n_arm],
                                train=train)

    def from_source(self, key: jax.Array, wrist: UInt8[Array, "b h w 3"], source_mask: Bool[Array, "b h w"],
                    gripper: Float[Array, " b"] | None, *, train: bool) -> WristMasks:
        """The variant's augmentation / fill / vote of given source masks (gripper g: overlap's T(g))."""
        b = wrist.shape[0]
        if wrist.shape[1:3] != (self.size, self.size):
            raise ValueError(f"wrist images are {wrist.shape}, expected letterboxed [b, {self.size}, {self.size}, 3]")
        src = source_mask
        vote = lambda m: augment.patch_mask(m, self.patch_size, pad_rows=self.pad_rows)  # noqa: E731
        if self.variant == "nomask":
            none = jnp.zeros((b, self.size, self.size), bool)
            return WristMasks(wrist, none, none, vote(none))
        keys = jax.random.split(key, b)  # one key per sample
        aug = self.augment_config
        src = src & self.band
        if not train:  # construction only, as at deployment: no fill, no augmentation
            mask = src
            if self.variant == "overlap":
                mask = src | jax.vmap(self._target)(keys, jnp.clip(gripper, 0.0, 1.0))
            return WristMasks(wrist, src, mask & self.band, vote(mask & self.band))
        rows, cols = self.band_rows, self.band_cols
        img_b, src_b = wrist[:, rows, cols], src[:, rows, cols]  # the image band: [b, 126, 224] for DROID
        if self.variant == "cloak":  # (= augment_batch(keys, wrist, src, aug, pad_rows=self.pad_rows))
            img_b, mask_b = augment.augment_batch(keys, img_b, src_b, aug)
        elif self.variant == "noaug":  # roll-fill only: (dh, dw) ~ U{ceil(H/3) .. floor(2H/3)} per band axis
            (hl, hh), (wl, wh) = aug.roll_bounds(img_b.shape[1]), aug.roll_bounds(img_b.shape[2])
            roll = jax.random.randint(key, (b, 2), jnp.array([hl, wl]), jnp.array([hh, wh]) + 1)
            img_b, mask_b = jax.vmap(augment.roll_fill)(img_b, src_b, roll), src_b
        else:  # overlap: M' = M u T(g), disks removed, roll-fill on M
            def one(k, img, m, gg):
                k_target, k_aug = jax.random.split(k)
                return augment.overlap_augment(k_aug, img, m, self._target(k_target, gg)[rows, cols], aug)

            img_b, mask_b = jax.vmap(one)(keys, img_b, src_b, jnp.clip(gripper, 0.0, 1.0))
        image = wrist.at[:, rows, cols].set(img_b)
        mask = jnp.zeros_like(src).at[:, rows, cols].set(mask_b)  # letterbox padding: never masked
        return WristMasks(image, src, mask, vote(mask))

    def _target(self, key: jax.Array, g: Float[Array, ""]) -> Bool[Array, "h w"]:
        """T(g) of one known target, drawn uniformly from `overlap_targets`."""
        i = jax.random.randint(key, (), 0, self.target_sdfs.shape[0])
        return augment.target_mask(jnp.asarray(self.target_sdfs)[i], g)
