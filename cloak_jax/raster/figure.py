"""The mask figure: each embodiment's wrist view (MuJoCo's colour render) with our mask on top.

`write_overlay_png(path, embodiments)` writes one PNG: a row per embodiment, a column per
gripper opening (0 = open, 1 = closed), each panel MuJoCo's RGB render from the nominal wrist
camera with `render_mask` tinted magenta and its outline drawn solid.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from cloak_jax.raster.reference import MujocoMaskRenderer
from cloak_jax.raster.render import render_mask

_MAGENTA = (255, 0, 255)


def overlay(rgb: np.ndarray, mask: np.ndarray, color=_MAGENTA, alpha: float = 0.45) -> np.ndarray:
    """uint8 [h, w, 3]: `rgb` tinted by `color` on `mask`, with the mask's 1-px outline solid."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    mask = np.asarray(mask, dtype=bool)
    out = rgb.astype(np.float32)
    out[mask] = (1 - alpha) * out[mask] + alpha * np.asarray(color, np.float32)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0
    out[mask & ~inner] = color
    return out.round().astype(np.uint8)


def _wrist_K(embodiment, height: int, width: int) -> np.ndarray:
    cam = embodiment.wrist_camera
    K_fn = getattr(cam, "K", None) or embodiment.K
    return np.asarray(K_fn(height, width), dtype=np.float64)


def overlay_panels(embodiment, gripper: Sequence[float] = (0.0, 1.0), height: int = 180,
                   width: int = 320, arm_q: np.ndarray | None = None) -> list[np.ndarray]:
    """One overlay panel per gripper opening for one embodiment (nominal wrist camera)."""
    cam = embodiment.wrist_camera
    K = _wrist_K(embodiment, height, width)
    T_ee_cam = np.asarray(cam.T_ee_cam, dtype=np.float64)
    if arm_q is None:
        arm_q = np.zeros(len(embodiment.arm_joints))
    ref = MujocoMaskRenderer(embodiment.mj_model, embodiment.ee_geoms, height, width)
    panels = []
    try:
        for g in gripper:
            qpos = np.asarray(embodiment.qpos(arm_q, g), dtype=np.float64)
            mask = np.asarray(render_mask(embodiment, qpos, T_ee_cam, K, height, width))
            ref.set_state(qpos)
            rgb = ref.render_rgb(ref.body_pose(cam.body) @ T_ee_cam, K)
            panels.append(overlay(rgb, mask))
    finally:
        ref.close()
    return panels


def write_overlay_png(path: str, embodiments: Sequence, names: Sequence[str] | None = None,
                      gripper: Sequence[float] = (0.0, 1.0), height: int = 180,
                      width: int = 320) -> np.ndarray:
    """Write the figure to `path` (PNG); returns it as uint8 [rows*h, cols*w, 3] RGB."""
    names = list(names) if names is not None else [
        getattr(e, "name", f"embodiment {i}") for i, e in enumerate(embodiments)]
    rows = []
    for emb, name in zip(embodiments, names):
        panels = overlay_panels(emb, gripper, height, width)
        for p, g in zip(panels, gripper):
            cv2.putText(p, f"{name}  g={g:.2f}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate(panels, axis=1))
    fig = np.concatenate(rows, axis=0)
    if not cv2.imwrite(str(path), cv2.cvtColor(fig, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return fig
