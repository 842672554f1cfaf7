"""Embodiment masks: a batched JAX rasterizer of the end-effector in its own wrist camera.

Public API: `render_mask` (one call for any batch), `MaskRenderer` (the same, for a model and
geom set given directly), `MujocoMaskRenderer` (MuJoCo's segmentation render: the reference),
`write_overlay_png` (the figure). Conventions are in `kernel.py` (coverage rule) and
`render.py` (frames, batching).
"""

from cloak_jax.raster.figure import overlay, write_overlay_png
from cloak_jax.raster.kernel import dilate
from cloak_jax.raster.mesh import Mesh, prepare
from cloak_jax.raster.reference import MujocoMaskRenderer
from cloak_jax.raster.render import (MaskRenderer, check_intrinsics, check_rigid,
                                     mask_renderer, render_mask)

__all__ = [
    "MaskRenderer", "Mesh", "MujocoMaskRenderer", "check_intrinsics", "check_rigid", "dilate",
    "mask_renderer", "overlay", "prepare", "render_mask", "write_overlay_png",
]
