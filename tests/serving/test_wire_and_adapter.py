"""The wire format against openpi's own encoder, the DROID observation adapter (both wrist-image
forms, the full-qpos key, refusals) and the action-space conversion, without a server."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HW, openpi_client

from cloak_jax.letterbox import letterbox_geometry
from cloak_jax.serving import ObservationError, ServingSpec, WireError, packb, policy_observation, reply, unpackb
from cloak_jax.serving.actions import metadata
from cloak_jax.serving import observation as ob
from cloak_jax.serving.client import droid_observation


@pytest.fixture(scope="module")
def spec(umi):
    return ServingSpec(target=umi, image_size=224, action_horizon=4, wrist_native_hw=HW)


def test_the_bytes_are_openpis():
    openpi_client()
    from openpi_client import msgpack_numpy

    msg = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.uint8(7), "s": "x", "l": [1, 2.5],
           "img": np.zeros((2, 3, 3), np.uint8), "empty": np.zeros((0, 8)), "nested": {"t": np.bool_(True)}}
    assert packb(msg) == msgpack_numpy.packb(msg)
    back = unpackb(msgpack_numpy.packb(msg))
    for k in ("a", "img", "empty"):
        assert back[k].dtype == msg[k].dtype and np.array_equal(back[k], msg[k])
        assert not back[k].flags.writeable  # a view over the received bytes, as openpi's
    assert back["b"] == 7 and back["b"].dtype == np.uint8 and back["nested"]["t"] is np.True_
    assert np.array_equal(msgpack_numpy.unpackb(packb(msg))["a"], msg["a"])


def test_the_wire_refuses_what_it_cannot_carry():
    for bad in (np.array([object()]), np.zeros(2, np.complex64), np.zeros(2, "V4")):
        with pytest.raises(WireError, match="unsupported dtype"):
            packb({"x": bad})
    with pytest.raises(TypeError, match="cannot encode set"):
        packb({"x": {1, 2}})
    forged = packb({"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}})
    with pytest.raises(WireError, match="unsupported dtype object"):
        unpackb(forged)
    with pytest.raises(WireError, match="malformed array map"):
        unpackb(packb({"x": {b"__ndarray__": True, b"data": b""}}))
    with pytest.raises(WireError, match="not a msgpack message"):
        unpackb(b"\xc1")


def _req(rs, umi, wrist, **kw):
    ext = rs.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    return droid_observation(wrist, ext, umi.arm_home(), 0.4, "open the drawer", **kw)


def test_a_native_frame_goes_through_and_a_224_frame_is_cropped_to_its_band(spec, umi):
    rs = np.random.default_rng(0)
    for hw in [HW, (720, 1280), (360, 640)]:  # any size of the camera's aspect
        native = rs.integers(0, 256, hw + (3,), dtype=np.uint8)
        obs, info = policy_observation(_req(rs, umi, native), spec)
        assert info["wrist_form"] == "native" and obs["wrist"] is native
    lb = np.zeros((224, 224, 3), np.uint8)
    lb[49:175] = rs.integers(1, 256, (126, 224, 3), dtype=np.uint8)
    obs, info = policy_observation(_req(rs, umi, lb), spec)
    assert info["wrist_form"] == "224" and obs["wrist"].shape == (126, 224, 3)
    np.testing.assert_array_equal(obs["wrist"], lb[49:175])
    g = letterbox_geometry(126, 224, 224, 224)  # the policy letterboxes the crop back onto the same rows
    assert g.resized_hw == (126, 224) and g.pad_top == 49
    np.testing.assert_allclose(obs["qpos"], np.asarray(umi.qpos(umi.arm_home(), 0.4)), atol=1e-7)
    np.testing.assert_allclose(info["arm"], umi.arm_home(), atol=1e-6)

    lb[10, 5] = 3  # a 224 frame with content in its padding rows came from another size
    with pytest.raises(ObservationError, match="rows outside \\[49, 175\\) are zero padding"):
        policy_observation(_req(rs, umi, lb), spec)
    for hw in [(200, 200), (180, 330), (240, 320)]:  # not the camera's aspect
        with pytest.raises(ObservationError, match=f"{hw[0]} x {hw[1]}: unsupported size"):
            policy_observation(_req(rs, umi, np.zeros(hw + (3,), np.uint8)), spec)
    # a 4:3 camera: its own band (rows 28..196)
    spec43 = ServingSpec(target=umi, image_size=224, action_horizon=4, wrist_native_hw=(480, 640))
    lb43 = np.zeros((224, 224, 3), np.uint8)
    lb43[28:196] = 9
    assert policy_observation(_req(rs, umi, lb43), spec43)[0]["wrist"].shape == (168, 224, 3)
    with pytest.raises(ValueError, match="padded columns"):
        ServingSpec(target=umi, image_size=224, action_horizon=4, wrist_native_hw=(320, 180))


def test_the_full_qpos_key_replaces_the_joint_keys_and_must_agree_with_them(spec, umi):
    rs = np.random.default_rng(1)
    wrist = np.zeros(HW + (3,), np.uint8)
    q = np.asarray(umi.qpos(umi.arm_home(), 0.2), np.float64)
    q[-1] += 0.004  # fingers apart from what g alone would give
    msg = {k: v for k, v in _req(rs, umi, wrist, qpos=q).items() if k not in (ob.JOINTS, ob.GRIPPER)}
    obs, _ = policy_observation(msg, spec)
    np.testing.assert_array_equal(obs["qpos"], q)
    obs, _ = policy_observation(_req(rs, umi, wrist, qpos=q), spec)  # joints sent too, and they agree
    np.testing.assert_array_equal(obs["qpos"], q)
    bad = _req(rs, umi, wrist, qpos=q)
    bad[ob.JOINTS] = bad[ob.JOINTS] + 0.1
    with pytest.raises(ObservationError, match="disagree on the arm joints"):
        policy_observation(bad, spec)
    with pytest.raises(ObservationError, match=f"expected {umi.nq} numbers"):
        policy_observation(dict(msg, **{ob.QPOS: q[:-1]}), spec)
    with pytest.raises(ObservationError, match="lacks \\['observation/joint_position', 'observation/gripper"):
        policy_observation({k: v for k, v in msg.items() if k != ob.QPOS}, spec)


def test_joint_velocity_actions_integrate_back_to_the_position_targets(spec, umi):
    rs = np.random.default_rng(2)
    arm_now = umi.arm_home()
    arm = arm_now + np.cumsum(rs.uniform(-0.1, 0.1, (4, 7)), axis=0)
    arm[2:, 3] += 0.3  # one step DROID cannot follow (0.3 rad > 0.2 rad per step)
    g = np.array([0.0, 0.3, 0.9, 1.0])
    out = type("Out", (), dict(arm=arm, gripper=g, actions=np.zeros((4, umi.nq)), state_tip_err=0.0,
                               chunk_tip_err=np.zeros(4)))
    pos = reply(out, spec, arm_now)
    np.testing.assert_array_equal(pos["actions"], np.c_[arm, g])
    vel = reply(out, ServingSpec(target=umi, image_size=224, action_horizon=4, wrist_native_hw=HW,
                                 action_space="joint_velocity"), arm_now)
    # DROID's controller: q_next = q + v * max_joint_delta per 15 Hz step
    np.testing.assert_allclose(arm_now + np.cumsum(vel["actions"][:, :7] * 0.2, axis=0), arm, atol=1e-12)
    np.testing.assert_array_equal(vel["actions"][:, 7], g)
    assert vel["velocity_saturated"].tolist() == [False, False, True, False]


def test_chunk_len_fits_the_reply_to_openpis_stock_droid_client(umi):
    """openpi's examples/droid/main.py asserts a [10, 8] chunk: a shorter model chunk is held at its
    last target (zero velocity), a longer one cut; every per-step key follows; metadata says both."""
    rs = np.random.default_rng(3)
    arm_now = umi.arm_home()
    arm = arm_now + np.cumsum(rs.uniform(-0.05, 0.05, (4, 7)), axis=0)
    out = type("Out", (), dict(arm=arm, gripper=np.array([0.0, 0.2, 0.6, 1.0]), actions=rs.normal(size=(4, umi.nq)),
                               state_tip_err=0.0, chunk_tip_err=np.array([1e-3, 2e-3, 3e-3, 4e-3])))
    for n in (10, 2):
        spec = ServingSpec(target=umi, image_size=224, action_horizon=4, wrist_native_hw=HW,
                           action_space="joint_velocity", chunk_len=n)
        r = reply(out, spec, arm_now)
        assert r["actions"].shape == (n, 8) and r["qpos_actions"].shape == (n, umi.nq)
        assert r["chunk_tip_err"].shape == r["velocity_saturated"].shape == (n,)
        k = min(n, 4)
        np.testing.assert_allclose(arm_now + np.cumsum(r["actions"][:k, :7] * 0.2, axis=0), arm[:k], atol=1e-12)
        if n > 4:  # the held steps: no motion, the last gripper command, the last residual
            np.testing.assert_array_equal(r["actions"][4:, :7], 0.0)
            np.testing.assert_array_equal(r["actions"][4:, 7], 1.0)
            np.testing.assert_array_equal(r["chunk_tip_err"][4:], 4e-3)
            np.testing.assert_array_equal(r["qpos_actions"][4:], np.repeat(out.actions[-1:], n - 4, axis=0))
        meta = metadata(spec)
        assert meta["action_horizon"] == n and meta["model_action_horizon"] == 4
    with pytest.raises(ValueError, match="chunk_len 0"):
        ServingSpec(target=umi, image_size=224, action_horizon=4, wrist_native_hw=HW, chunk_len=0)
