"""`Policy.infer` outputs -> the reply a client executes, in either action space; the metadata.

Reply keys (numpy arrays; H = the reply's chunk length, na = the target's arm joints, nq its qpos).
H is the model's action horizon unless `ServingSpec.chunk_len` sets it: a shorter chunk is the
model's first H steps, a longer one holds the model's last target for the extra steps (so their
joint velocities are 0). openpi's stock DROID client asserts a [10, 8] chunk (examples/droid/main.py
at openpi 326195c), so `serve_policy.py --action-space joint_velocity` sends 10 steps by default.

    actions          float64 [H, na + 1]  per `ServingSpec.action_space`:
                       joint_position  the target's arm joint targets (rad) + its gripper g
                                       (0 = open, 1 = closed), the paper's action space:
                                       [H, 7 + 1] for the Franka targets (UMI, Robotiq, the hand:
                                       its fingers follow g by the description's open/closed
                                       interpolation), [H, 6 + 1] for the YAM
                       joint_velocity  DROID's action space, for openpi's stock DROID client:
                                       arm velocities v_t = (a_t - a_{t-1}) / max_joint_delta with
                                       a_{-1} = the arm joints received (DROID's controller moves a
                                       joint by v * 0.2 rad per 15 Hz step), + the gripper g as a
                                       position (DROID's gripper_action_space="position"). |v| > 1
                                       cannot be followed: DROID scales such a step down and the
                                       stock client clips to [-1, 1]; `velocity_saturated` flags them
    qpos_actions     float64 [H, nq]      the target's full qpos targets (fingers included)
    state_tip_err    float                m, how far the retargeted source state left the target's tips
    chunk_tip_err    float64 [H]          m, the same for each action of the chunk: refuse a chunk
                                          whose residuals are large (0 when the target is the source)
    velocity_saturated  bool [H]          joint_velocity only: a step with some |v| > 1

plus `server_timing` and `policy_timing` (`cloak_jax.serving.server`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cloak_jax.serving import observation as ob
from cloak_jax.serving.observation import ServingSpec

RESET = "reset"  # a request {"reset": True[, "seed": int]} starts a new episode (server docstring)


def fit_chunk(x: np.ndarray, n: int) -> np.ndarray:
    """x [H, ...] -> [n, ...]: its first n steps, or x with its last step repeated to n."""
    return x[:n] if len(x) >= n else np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)])


def reply(out: Any, spec: ServingSpec, arm_now: np.ndarray) -> dict:
    """The reply for one `PolicyOutput` (module docstring); arm_now: the arm joints received [na]."""
    n = spec.reply_len
    arm = fit_chunk(np.asarray(out.arm, np.float64), n)
    g = fit_chunk(np.asarray(out.gripper, np.float64), n)
    H, na = arm.shape
    assert g.shape == (H,) and arm_now.shape == (na,), (arm.shape, g.shape, arm_now.shape)
    r = {"qpos_actions": fit_chunk(np.asarray(out.actions, np.float64), n), "state_tip_err": float(out.state_tip_err),
         "chunk_tip_err": fit_chunk(np.asarray(out.chunk_tip_err, np.float64), n)}
    if spec.action_space == "joint_velocity":
        v = np.diff(np.concatenate([arm_now[None], arm]), axis=0) / spec.max_joint_delta
        r["actions"] = np.concatenate([v, g[:, None]], axis=1)
        r["velocity_saturated"] = np.abs(v).max(axis=1) > 1.0
    else:
        r["actions"] = np.concatenate([arm, g[:, None]], axis=1)
    return r


def metadata(spec: ServingSpec) -> dict:
    """The first frame a client reads: target, action layout, horizon, image sizes, keys."""
    t = spec.target
    S = spec.image_size
    pad_top, rows = spec.band
    first = "velocity" if spec.action_space == "joint_velocity" else "position"
    return {
        "server": "cloak-jax", "protocol": "openpi-websocket", "target": t.name, "source": spec.source,
        "variant": spec.variant, "action_space": spec.action_space, "action_horizon": spec.reply_len,
        "model_action_horizon": int(spec.action_horizon),
        "action_layout": [f"{j}/{first}" for j in t.arm_joints] + ["gripper/position (0 = open)"],
        "qpos_layout": qpos_names(t), "control_hz": float(spec.control_hz),
        "max_joint_delta": float(spec.max_joint_delta), "image_size": [S, S],
        "wrist_native_hw": list(spec.wrist_native_hw), "wrist_224_band_rows": [pad_top, pad_top + rows],
        "observation_keys": {ob.WRIST: "uint8 [h, w, 3]: native wrist frame or its resize_with_pad to S x S",
                             ob.EXTERIOR: "uint8 [h, w, 3]", ob.JOINTS: f"float [{len(t.arm_joints)}] rad",
                             ob.GRIPPER: "float [1], 0 = open", ob.PROMPT: "str",
                             ob.QPOS: f"optional float [{t.nq}]: the full qpos, replaces the joint keys"},
        "reset_request": {RESET: True},
    }


def qpos_names(t) -> list[str]:
    """The name of each qpos entry of target t (arm joints, then fingers, by qpos address)."""
    names = [""] * t.nq
    for n, a in zip(t.arm_joints, np.asarray(t.arm_qadr)):
        names[int(a)] = n
    for n, a in zip(t.gripper_joints, np.asarray(t.gripper_qadr)):
        names[int(a)] = n
    return names


__all__ = ["RESET", "fit_chunk", "metadata", "qpos_names", "reply"]
