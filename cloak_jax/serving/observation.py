"""openpi DROID-client observations -> `Policy.infer` observations, validated with messages.

Keys (openpi's `examples/droid/main.py` sends the first five; values are numpy via the wire):

    observation/wrist_image_left      uint8 [h, w, 3]  the wrist camera, in one of two forms:
                                        native  a wide frame (w >= h) of the wrist camera's aspect,
                                                any resolution (e.g. 180 x 320, 720 x 1280)
                                        224     the S x S frame the client already letterboxed
                                                with `image_tools.resize_with_pad` from the native
                                                frame (S = the model's image size, 224)
    observation/exterior_image_1_left uint8 [h, w, 3]  one exterior camera, any size (letterboxed here)
    observation/joint_position        float [na]       the target's arm joints (rad; DROID's order)
    observation/gripper_position      float [1]        the gripper g in [0, 1] (**0 = open**, DROID's)
    prompt                            str
    observation/qpos                  float [nq]       cloak-jax's extra key, optional: the target's
                                                       full qpos (fingers included). Targets whose
                                                       fingers do not follow g alone (the hand driven
                                                       finger by finger) send it; it replaces
                                                       joint_position / gripper_position (which, if
                                                       sent too, must agree with its arm joints)

Other keys are ignored. Why the 224 form is cropped: the mask must be rendered for the frame
actually received. `resize_with_pad` put the native frame's image band at rows
[pad_top, pad_top + rh) (openpi's arithmetic, `cloak_jax.letterbox.letterbox_geometry` of the
wrist camera's native size); cropping that band gives an rh x S image that `Policy` letterboxes
back at scale 1 onto the same rows, with the intrinsics of that size (`WristCamera.K(rh, S)`:
the native ones rescaled, the same as letterboxing the native intrinsics). The padding rows must
be zero (resize_with_pad pads with 0): anything else means the frame came from another size.
An S x S frame is read as the 224 form unless the wrist camera's own frames are S x S.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import numpy as np

from cloak_jax.letterbox import letterbox_geometry
from cloak_jax.robots import Embodiment

WRIST = "observation/wrist_image_left"
EXTERIOR = "observation/exterior_image_1_left"
JOINTS = "observation/joint_position"
GRIPPER = "observation/gripper_position"
QPOS = "observation/qpos"
PROMPT = "prompt"
REQUIRED = (WRIST, EXTERIOR, PROMPT)
GRIP_TOL = 0.05  # g outside [0, 1] by at most this much is clipped (sensor noise); beyond, refused


class ObservationError(ValueError):
    """A request the policy cannot run on; the message names the key and the fix."""


@dataclasses.dataclass(frozen=True)
class ServingSpec:
    """What the server serves: the target and the shapes both sides agree on (sent as metadata)."""

    target: Embodiment  # the robot the policy runs on
    image_size: int  # S: the model's square image side (224)
    action_horizon: int  # H: actions per chunk the model samples
    wrist_native_hw: tuple[int, int]  # (h, w) the wrist camera's frame, which a 224-form frame was letterboxed from
    action_space: str = "joint_position"  # or "joint_velocity" (DROID's; cloak_jax.serving.actions)
    control_hz: float = 15.0  # the robot's control rate (DROID: 15 Hz); the velocity conversion's step
    max_joint_delta: float = 0.2  # rad per control step that DROID's joint velocity 1.0 stands for
    source: str = ""  # the embodiment the run trained on (metadata only)
    variant: str = ""  # the run's variant: cloak | noaug | overlap | nomask (metadata only)
    chunk_len: int | None = None  # steps per reply (None: H); fewer: the first ones, more: the last target held

    def __post_init__(self):
        h, w = (int(x) for x in self.wrist_native_hw)
        S = int(self.image_size)
        if w < h or letterbox_geometry(h, w, S, S).resized_hw[1] != S:
            raise ValueError(f"wrist native size {h} x {w} would be letterboxed to {S} x {S} with padded columns; "
                             "the policy needs wide wrist frames (w >= h), e.g. DROID's 180 x 320")
        if self.action_space not in ("joint_position", "joint_velocity"):
            raise ValueError(f"action_space {self.action_space!r}: use 'joint_position' or 'joint_velocity'")
        if self.chunk_len is not None and (isinstance(self.chunk_len, bool) or int(self.chunk_len) != self.chunk_len
                                           or self.chunk_len < 1):
            raise ValueError(f"chunk_len {self.chunk_len!r}: give a positive int (steps per reply), or None for the "
                             f"model's horizon ({self.action_horizon})")
        object.__setattr__(self, "wrist_native_hw", (h, w))

    @property
    def reply_len(self) -> int:
        """Steps in each reply's chunk: `chunk_len`, or the model's horizon."""
        return int(self.action_horizon if self.chunk_len is None else self.chunk_len)

    @property
    def band(self) -> tuple[int, int]:
        """(pad_top, rows) of the wrist camera's image band inside an S x S letterboxed frame."""
        g = letterbox_geometry(*self.wrist_native_hw, self.image_size, self.image_size)
        return g.pad_top, g.resized_hw[0]


def spec_from_policy(policy: Any, *, action_space: str = "joint_position",
                     wrist_hw: tuple[int, int] | None = None, control_hz: float = 15.0,
                     chunk_len: int | None = None) -> ServingSpec:
    """The ServingSpec of a `cloak_jax.policy.Policy`. wrist_hw: the wrist camera's frame size
    (None: its description's `native_size`; the intrinsics are rescaled to any size). chunk_len:
    steps per reply (None: the model's horizon; openpi's stock DROID client asserts 10)."""
    target = policy.target
    return ServingSpec(target=target, image_size=int(policy.size),
                       action_horizon=int(policy.model_config.action_horizon),
                       wrist_native_hw=tuple(target.wrist_camera.native_size if wrist_hw is None else wrist_hw),
                       action_space=action_space, control_hz=control_hz, source=policy.source.name,
                       variant=str(policy.variant), chunk_len=chunk_len)


@functools.lru_cache(maxsize=8)
def _qpos_fn(target: Embodiment):
    """`target.qpos(arm_q, g)` jitted once per robot (eager, its few ops cost ~10 ms a request)."""
    return jax.jit(target.qpos)


def _image(msg: dict, key: str) -> np.ndarray:
    x = msg[key]
    a = x if isinstance(x, np.ndarray) else None
    if a is None or a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3 or min(a.shape[:2]) < 1:
        got = f"{a.dtype}{list(a.shape)}" if a is not None else type(x).__name__
        raise ObservationError(f"{key} is {got}; expected one uint8 RGB image [h, w, 3] (HWC, no batch axis; "
                               "openpi_client.image_tools.convert_to_uint8 makes float images uint8)")
    return a


def _vector(msg: dict, key: str, n: int, what: str) -> np.ndarray:
    x = msg[key]
    try:
        a = np.asarray(x)
    except Exception:  # noqa: BLE001  (ragged lists and the like)
        a = None
    if a is None or a.dtype.kind not in "fiu" or a.size != n or a.ndim > 1:
        got = f"{a.dtype}{list(a.shape)}" if a is not None else type(x).__name__
        raise ObservationError(f"{key} is {got}; expected {n} numbers ({what}) as a float array [{n}]")
    a = a.astype(np.float64).reshape(n)
    if not np.all(np.isfinite(a)):
        raise ObservationError(f"{key} has NaN or inf at {np.flatnonzero(~np.isfinite(a)).tolist()}: "
                               "send the robot's measured joint state")
    return a


def wrist_frame(wrist: np.ndarray, spec: ServingSpec) -> tuple[np.ndarray, str]:
    """The wrist image to give the policy and its form ('native' or '224'), or an ObservationError."""
    S = spec.image_size
    h, w = wrist.shape[:2]
    pad_top, rows = spec.band
    if (h, w) == (S, S) and spec.wrist_native_hw != (S, S):
        outside = np.ones(S, bool)
        outside[pad_top:pad_top + rows] = False
        if wrist[outside].any():
            raise ObservationError(
                f"{WRIST} is {S} x {S}, read as resize_with_pad of the wrist camera's {spec.wrist_native_hw[0]} x "
                f"{spec.wrist_native_hw[1]} frame, whose rows outside [{pad_top}, {pad_top + rows}) are zero "
                "padding; these are not: send the native frame, or start the server with the wrist camera's "
                "frame size (--wrist-hw H W)")
        return wrist[pad_top:pad_top + rows], "224"
    if w < h or letterbox_geometry(h, w, S, S).resized_hw != (rows, S):
        hn, wn = spec.wrist_native_hw
        raise ObservationError(
            f"{WRIST} is {h} x {w}: unsupported size; send the wrist camera's frame ({hn} x {wn}, or any size of "
            f"that aspect, e.g. 180 x 320 for 16:9) or the {S} x {S} frame resize_with_pad makes of it")
    return wrist, "native"


def policy_observation(msg: Any, spec: ServingSpec) -> tuple[dict, dict]:
    """(obs for `Policy.infer`, info) from one request; info: the wrist form and the arm joints now."""
    if not isinstance(msg, dict):
        raise ObservationError(f"a request is a dict of observations, got {type(msg).__name__}")
    target = spec.target
    has_q = QPOS in msg
    needed = REQUIRED + (() if has_q else (JOINTS, GRIPPER))
    missing = [k for k in needed if k not in msg]
    if missing:
        raise ObservationError(f"request lacks {missing}; send {list(REQUIRED + (JOINTS, GRIPPER))} "
                               f"(or {QPOS}, the target's full qpos [{target.nq}], instead of the joint keys)")
    prompt = msg[PROMPT]
    if not isinstance(prompt, str) or not prompt.strip():
        raise ObservationError(f"{PROMPT} must be a non-empty str, got {type(prompt).__name__} {prompt!r:.60}")
    wrist, form = wrist_frame(_image(msg, WRIST), spec)
    exterior = _image(msg, EXTERIOR)

    na = len(target.arm_joints)
    arm_idx = np.asarray(target.arm_qadr)
    if has_q:
        q = _vector(msg, QPOS, target.nq, f"{target.name}'s full qpos: arm {na} + fingers {len(target.gripper_joints)}")
        if JOINTS in msg:
            arm = _vector(msg, JOINTS, na, f"{target.name}'s arm joints")
            if np.max(np.abs(arm - q[arm_idx])) > 1e-3:
                raise ObservationError(f"{JOINTS} and {QPOS} disagree on the arm joints (max "
                                       f"{np.max(np.abs(arm - q[arm_idx])):.3g} rad): send one state")
    else:
        arm = _vector(msg, JOINTS, na, f"{target.name}'s arm joints {list(target.arm_joints)}")
        g = float(_vector(msg, GRIPPER, 1, "the gripper g in [0, 1], 0 = open")[0])
        if not -GRIP_TOL <= g <= 1 + GRIP_TOL:
            raise ObservationError(f"{GRIPPER} is {g:.4g}; expected g in [0, 1] (0 = open, 1 = closed)")
        q = np.asarray(_qpos_fn(target)(arm, float(np.clip(g, 0.0, 1.0))), np.float64)
    obs = {"wrist": wrist, "exterior": exterior, "qpos": q, "prompt": prompt}
    return obs, {"wrist_form": form, "arm": q[arm_idx]}


__all__ = ["EXTERIOR", "GRIPPER", "JOINTS", "PROMPT", "QPOS", "WRIST", "ObservationError", "ServingSpec",
           "policy_observation", "spec_from_policy", "wrist_frame"]
