"""Cloak mask augmentation and patch-grid masking: pure, fixed-shape, jittable kernels.

    image_aug, mask_aug = augment(key, image, mask)            # one example, traceable
    images_aug, masks_aug = augment_batch(keys, images, masks) # jitted vmap, one key each
    tokens_masked = patch_mask(masks_aug, patch_size=14)       # [B, 256] for 224 x 224

`augment = apply . sample_params`; `AugmentConfig` holds the paper's ranges (supplement,
Algorithm 2). The Overlap baseline's masks are in `overlap`. Conventions (pixel centers,
boundary, scale with image size, letterbox padding) are in the submodules' docstrings.
`image` holds openpi's training-time image augmentation (crop, rotation, colour jitter).
"""

from cloak_jax.augment.config import AugmentConfig as AugmentConfig
from cloak_jax.augment.config import AugmentParams as AugmentParams
from cloak_jax.augment.geometry import boundary as boundary
from cloak_jax.augment.geometry import capsule_mask as capsule_mask
from cloak_jax.augment.geometry import disk_mask as disk_mask
from cloak_jax.augment.geometry import sample_pixels as sample_pixels
from cloak_jax.augment.image import ImageAugmentConfig as ImageAugmentConfig
from cloak_jax.augment.image import augment_images as augment_images
from cloak_jax.augment.kernels import apply as apply
from cloak_jax.augment.kernels import augment as augment
from cloak_jax.augment.kernels import augment_batch as augment_batch
from cloak_jax.augment.kernels import capsules_union as capsules_union
from cloak_jax.augment.kernels import disks_union as disks_union
from cloak_jax.augment.kernels import roll_fill as roll_fill
from cloak_jax.augment.kernels import sample_params as sample_params
from cloak_jax.augment.overlap import mask_sdf as mask_sdf
from cloak_jax.augment.overlap import mask_sdfs as mask_sdfs
from cloak_jax.augment.overlap import overlap_augment as overlap_augment
from cloak_jax.augment.overlap import overlap_augment_batch as overlap_augment_batch
from cloak_jax.augment.overlap import overlap_sample_params as overlap_sample_params
from cloak_jax.augment.overlap import target_mask as target_mask
from cloak_jax.augment.patch import letterbox_pad_rows as letterbox_pad_rows
from cloak_jax.augment.patch import patch_mask as patch_mask
