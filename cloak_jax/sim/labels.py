"""Privileged labels of a scene's first frame: which object the prompt names, and where each object is.

For perception probes and pre-training (`experiments/pretrain_vision.py`, `docs/sim/localize_probe.py`) on
first frames rendered by `docs/sim/render_scenes.py`: the source robot at home, the nominal wrist
camera, the trial's exterior camera. A *name code* is the one-hot task, colour and kind of an
object (a perfect parse of the prompt: no language to learn); an object's *patch* is the row-major
index of the 14-px patch of the 224 x 224 letterboxed frame its centre projects to.
"""

from __future__ import annotations

import numpy as np

from cloak_jax import scene
from cloak_jax.letterbox import letterbox_intrinsics


def target_xy(trial: dict) -> np.ndarray:
    """[2] the table position of what the prompt acts on (the towel for fold, else objects[0])."""
    return np.asarray(trial["towel"]["pos"][:2] if trial["task"] == "fold" else trial["objects"][0]["pos"][:2])


def container_xy(trial: dict) -> tuple[np.ndarray, bool]:
    """([2] the table position of the prompt's second noun (the container: pick and place's, remove's,
    move's reference), present); fold has none."""
    c = trial.get("container")
    return (np.asarray(c["pos"][:2], np.float32), True) if c else (np.zeros(2, np.float32), False)


def name_code(trial: dict, colors: list[str], kinds: list[str], tasks: list[str]) -> np.ndarray:
    """One-hot task, colour and kind of the prompt's object (the towel: its task only)."""
    v = np.zeros(len(tasks) + len(colors) + len(kinds), np.float32)
    v[tasks.index(trial["task"])] = 1
    if trial["task"] != "fold":
        o = trial["objects"][0]
        v[len(tasks) + colors.index(o["color"])] = 1
        v[len(tasks) + len(colors) + kinds.index(o["kind"])] = 1
    return v


def vocab(trials: list[dict]) -> tuple[list[str], list[str]]:
    """(colours, kinds) of every object in `trials`, sorted: the name codes' layout."""
    return (sorted({o["color"] for t in trials for o in t["objects"]}),
            sorted({o["kind"] for t in trials for o in t["objects"]}))


def _others(trial: dict) -> list[dict]:
    return trial["objects"] if trial["task"] == "fold" else trial["objects"][1:]


def object_codes(trial: dict, colors: list[str], kinds: list[str], tasks: list[str], m: int) -> np.ndarray:
    """[m, code] the name code of each of the scene's objects (row 0 the prompt's: the towel for
    fold), zero-padded."""
    out = np.zeros((m, len(tasks) + len(colors) + len(kinds)), np.float32)
    rows = [name_code(trial, colors, kinds, tasks)]
    rows += [name_code({"task": trial["task"], "objects": [o]}, colors, kinds, tasks) for o in _others(trial)]
    out[: min(m, len(rows))] = np.stack(rows)[:m]
    return out


def object_points(trial: dict, m: int) -> tuple[np.ndarray, np.ndarray]:
    """([m, 3] world centres in `object_codes`' order, [m] present); the towel lies on the table."""
    first = trial["towel"] if trial["task"] == "fold" else trial["objects"][0]
    top = list(first["pos"][:3]) if len(first["pos"]) >= 3 else list(first["pos"][:2]) + [scene.TABLE_Z]
    pts = [top] + [list(o["pos"][:3]) for o in _others(trial)]
    xyz, ok = np.zeros((m, 3)), np.zeros(m, bool)
    n = min(m, len(pts))
    xyz[:n], ok[:n] = np.asarray(pts[:n], np.float64), True
    return xyz, ok


def home_wrist_camera() -> tuple[np.ndarray, np.ndarray]:
    """(T_world_cam, K at 180 x 320) of the source's wrist camera at home (nominal T_ee_cam)."""
    from cloak_jax import robots
    from cloak_jax.sim import trials
    from cloak_jax.sim.env import SimEnv

    env = SimEnv(robots.load(robots.SOURCE), trials.make_trial("move", trials.DATA_SEED_BASE, 0), render=False)
    try:
        return env.T_world_ee() @ env.T_ee_cam, env.K_wrist
    finally:
        env.close()


def camera_for(trial: dict, camera: str, wrist: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_cam, K letterboxed to 224 x 224) of a first frame; wrist: `home_wrist_camera()`."""
    if camera not in ("wrist", "exterior"):
        raise ValueError(f"camera {camera!r}: use 'wrist' or 'exterior'")
    T, K = wrist if camera == "wrist" else scene.exterior_camera(np.random.default_rng([trial["scene_seed"], 1]))
    return T, np.asarray(letterbox_intrinsics(K, scene.HEIGHT, scene.WIDTH, 224, 224))


def patch_of(xyz: np.ndarray, T: np.ndarray, K: np.ndarray, grid: int = 16, patch: int = 14) -> np.ndarray:
    """[m] row-major patch index of each point's pixel (OpenCV camera T_world_cam, K); -1 behind the
    camera or off the frame."""
    pc = (np.linalg.inv(T) @ np.c_[xyz, np.ones(len(xyz))].T)[:3].T
    uvw = pc @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    c, r = np.floor((u + 0.5) / patch), np.floor((v + 0.5) / patch)
    ok = (pc[:, 2] > 1e-3) & (c >= 0) & (c < grid) & (r >= 0) & (r < grid)
    return np.where(ok, r * grid + c, -1).astype(np.int32)


def scene_labels(trials: list[dict], camera: str, colors: list[str], kinds: list[str], tasks: list[str],
                 m: int = 6) -> dict[str, np.ndarray]:
    """Per scene: "code" [n, c] the prompt's name code, "xy" [n, 2] its table position, "task" [n],
    "object_codes" [n, m, c], "object_patch" [n, m] (-1: absent or out of frame), "container_xy"
    [n, 2] and "has_container" [n] (`container_xy`)."""
    wrist = home_wrist_camera() if camera == "wrist" else None
    where = []
    for t in trials:
        xyz, ok = object_points(t, m)
        where.append(np.where(ok, patch_of(xyz, *camera_for(t, camera, wrist)), -1))
    return {"code": np.stack([name_code(t, colors, kinds, tasks) for t in trials]),
            "xy": np.stack([target_xy(t) for t in trials]).astype(np.float32),
            "task": np.array([tasks.index(t["task"]) for t in trials]),
            "object_codes": np.stack([object_codes(t, colors, kinds, tasks, m) for t in trials]),
            "object_patch": np.stack(where).astype(np.int32),
            "container_xy": np.stack([container_xy(t)[0] for t in trials]),
            "has_container": np.array([container_xy(t)[1] for t in trials])}


def task_mean_rmse(train: dict, held: dict) -> float:
    """The floor of a localization score: RMSE (m) of predicting each held-out scene's named object
    at its task's mean position over the training scenes (`scene_labels` dicts)."""
    mean = np.stack([train["xy"][train["task"] == k].mean(0) for k in held["task"]])
    return float(np.sqrt(np.mean(np.sum((mean - held["xy"]) ** 2, -1))))


__all__ = ["camera_for", "container_xy", "home_wrist_camera", "name_code", "object_codes", "object_points", "patch_of",
           "scene_labels", "target_xy", "task_mean_rmse", "vocab"]
