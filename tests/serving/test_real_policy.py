"""The real `cloak_jax.policy.Policy` (debug model) behind the server, driven by openpi's own
client with DROID-shaped observations in both wrist-image forms: the replies are what
`Policy.infer` gives in-process for the same inputs, and the 224 form is masked for the frame
received (the native frame's mask, pixel for pixel). One policy, compiled once for the module
(its first call is most of this file's time); the source robot as target keeps retargeting out
of the compile (the server passes a target's qpos through unchanged either way)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import HW, openpi_client
from flax import nnx

from cloak_jax.policy import TIMING_PARTS
from cloak_jax.serving import PolicyServer, spec_from_policy
from cloak_jax.serving import observation as ob
from cloak_jax.serving.client import droid_observation

wcp = openpi_client()


@pytest.fixture(scope="module")
def policy():
    """A debug-model Policy on the source, from a nudged random init: the init's zero adaRMSNorm
    gates would leave the actions blind to images and prompt (test_policy.py's reason)."""
    from cloak_jax.policy import Policy
    from cloak_jax.train import TrainConfig
    from cloak_jax.train.source import toy_norm_stats

    config = TrainConfig(variant="cloak", model="debug")
    graphdef, params = nnx.split(config.model_config().create(jax.random.key(0)), nnx.Param)  # one jitted init
    rs = np.random.default_rng(11)  # the nudge on the host: no compile per parameter shape
    params = jax.tree.map(lambda p: jnp.asarray(np.asarray(p) + 0.05 * rs.standard_normal(p.shape).astype(p.dtype)),
                          params)
    return Policy(config, graphdef, params, toy_norm_stats(config.source_embodiment), config.source_embodiment)


def test_openpi_client_gets_policy_infer_actions_for_both_image_forms(policy):
    from openpi_client import image_tools

    target = policy.target
    rs = np.random.default_rng(0)
    arm, g = target.arm_home() + rs.uniform(-0.2, 0.2, 7), 0.35
    wrist = rs.integers(0, 256, HW + (3,), dtype=np.uint8)
    exterior = rs.integers(0, 256, HW + (3,), dtype=np.uint8)
    native = droid_observation(wrist, exterior, arm, g, "pick up the red cube")
    lb = droid_observation(image_tools.resize_with_pad(wrist, 224, 224), image_tools.resize_with_pad(exterior, 224, 224),
                           arm, g, "pick up the red cube")
    spec = spec_from_policy(policy, wrist_hw=HW)
    with PolicyServer(policy, spec, port=0) as server:
        client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
        meta = client.get_server_metadata()
        replies = [client.infer(native), client.infer(lb)]
        again = wcp.WebsocketClientPolicy("127.0.0.1", server.port).infer(native)  # a new connection: reset
    H = policy.model_config.action_horizon
    assert meta["target"] == target.name and meta["action_horizon"] == H and meta["image_size"] == [224, 224]

    # in-process, independently: the same episode from reset(), the 224 frame's band cut by hand
    q = np.asarray(target.qpos(arm, g))
    policy.reset()
    outs = [policy.infer({"wrist": wrist, "exterior": exterior, "qpos": q, "prompt": "pick up the red cube"}),
            policy.infer({"wrist": lb[ob.WRIST][49:175], "exterior": lb[ob.EXTERIOR], "qpos": q,
                          "prompt": "pick up the red cube"})]
    for rep, out in zip(replies, outs):
        assert rep["actions"].shape == (H, 8)
        np.testing.assert_array_equal(rep["actions"], np.c_[out.arm, out.gripper])
        np.testing.assert_array_equal(rep["qpos_actions"], out.actions)
        np.testing.assert_array_equal(rep["chunk_tip_err"], out.chunk_tip_err)
        assert rep["state_tip_err"] == out.state_tip_err
        # the policy's own laps of that request: every step, each inside the server's timing of the call
        pt = rep["policy_timing"]
        assert set(pt) == {"infer_ms"} | {f"{k}_ms" for k in TIMING_PARTS}
        assert all(pt[f"{k}_ms"] > 0 for k in ("trg2src", "mask", "model", "src2trg"))
        assert min(pt.values()) >= 0 and sum(pt[f"{k}_ms"] for k in TIMING_PARTS) <= pt["infer_ms"]
    assert set(policy.last_timing) == set(TIMING_PARTS) | {"total"}
    assert policy.last_timing["total"] == pytest.approx(sum(policy.last_timing[k] for k in TIMING_PARTS))
    np.testing.assert_array_equal(again["actions"], replies[0]["actions"])
    assert not np.array_equal(replies[0]["actions"], replies[1]["actions"])  # the images (and noise) differ

    # the 224 form: the model saw the frame received, masked as the native frame would be
    np.testing.assert_array_equal(outs[1].wrist, lb[ob.WRIST])
    np.testing.assert_array_equal(outs[1].wrist_mask, outs[0].wrist_mask)
    np.testing.assert_array_equal(outs[1].patch_mask, outs[0].patch_mask)
    assert 10 < int(outs[0].patch_mask.sum()) < 200
