"""The independent reference: MuJoCo's own segmentation render of the end-effector geoms.

`MujocoMaskRenderer` renders, with `mujoco.Renderer` (OpenGL; EGL headless), the pixels where
any of the given geoms is the front-most object, for a camera given exactly as our rasterizer
takes it (OpenCV optical frame `T_world_cam`, pinhole `K`). It is the accuracy bar of
`cloak_jax.raster` (tests, `experiments/bench_raster.py`) and the baseline of its benchmark.

The camera is set exactly from (T_world_cam, K) by `cloak_jax.mj_render.set_scene_camera` (the
OpenGL frustum implied by K under the pixel-centre convention; MuJoCo's model cameras only have
a fovy), the same code that renders the quickstart's wrist views.

Geoms that are not in the mask set are moved to a hidden geom group (in a private copy of the
model) so they cannot occlude the end-effector, exactly as our union-without-depth-test cannot;
sites are hidden for the same reason. Multisampling is turned off so coverage is decided at
pixel centres, as OpenGL does without MSAA.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from cloak_jax.mj_render import clip_planes, offscreen_model, set_scene_camera

_HIDDEN_GROUP = 5  # geom group (0..5) that the reference scene option switches off


class MujocoMaskRenderer:
    """Segmentation masks of `geom_ids` rendered by MuJoCo for arbitrary OpenCV cameras.

    mj_model: the model (it is copied; the caller's model is left untouched).
    geom_ids: MuJoCo geom ids whose union is the mask.
    height, width: image size in pixels.
    znear: near clip plane in m (the distance along the optical axis, as in our rasterizer);
      default: MuJoCo's own, `vis.map.znear * stat.extent`.
    """

    def __init__(self, mj_model: mujoco.MjModel, geom_ids, height: int, width: int,
                 znear: float | None = None, zfar: float | None = None):
        m = copy.deepcopy(mj_model)
        self.geom_ids = np.asarray(sorted(set(int(g) for g in geom_ids)), dtype=np.int64)
        keep = np.zeros(m.ngeom, dtype=bool)
        keep[self.geom_ids] = True
        m.geom_group[~keep] = _HIDDEN_GROUP
        m.geom_group[keep] = 0
        # Pixel-centre coverage (no MSAA); the framebuffer must be large enough for the image.
        m.vis.quality.offsamples = 0
        m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)
        m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
        self.model = m
        self.data = mujoco.MjData(m)
        self.height, self.width = int(height), int(width)
        mj_near, mj_far = clip_planes(m)
        self.znear = mj_near if znear is None else float(znear)
        self.zfar = mj_far if zfar is None else float(zfar)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 1
        self.option.geomgroup[_HIDDEN_GROUP] = 0
        self.option.sitegroup[:] = 0
        self.renderer = mujoco.Renderer(m, self.height, self.width)
        self.renderer.enable_segmentation_rendering()
        self._rgb_renderer = None  # made on first use: the full, unhidden scene with MSAA
        self._source_model = mj_model

    def close(self) -> None:
        self.renderer.close()
        if self._rgb_renderer is not None:
            self._rgb_renderer[0].close()

    def set_state(self, qpos: np.ndarray) -> None:
        """Poses the model at `qpos` with MuJoCo's own (C) kinematics."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)

    def body_pose(self, body: int | str) -> np.ndarray:
        """4x4 world pose of a body at the current state."""
        b = self.model.body(body).id if isinstance(body, str) else int(body)
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def _set_camera(self, scene: mujoco.MjvScene, T_world_cam: np.ndarray, K: np.ndarray):
        set_scene_camera(scene, T_world_cam, K, self.height, self.width, self.znear, self.zfar)

    def render_rgb(self, T_world_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
        """uint8 [height, width, 3]: MuJoCo's colour render of the whole model, same camera."""
        if self._rgb_renderer is None:
            m = offscreen_model(self._source_model, self.height, self.width)
            d = mujoco.MjData(m)
            self._rgb_renderer = (mujoco.Renderer(m, self.height, self.width), m, d)
        r, m, d = self._rgb_renderer
        d.qpos[:] = self.data.qpos
        mujoco.mj_forward(m, d)
        r.update_scene(d, camera=-1)
        self._set_camera(r.scene, T_world_cam, K)
        return r.render()

    def render(self, T_world_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
        """bool [height, width]: pixels whose front-most object is one of `geom_ids`.

        T_world_cam: 4x4, camera pose in the world, OpenCV optical frame (x right, y down,
          z forward). K: 3x3 pinhole intrinsics (zero skew) for this image size.
        Call `set_state` first.
        """
        r = self.renderer
        r.update_scene(self.data, camera=-1, scene_option=self.option)
        self._set_camera(r.scene, T_world_cam, K)
        seg = r.render()
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        return is_geom & np.isin(seg[..., 0], self.geom_ids)
