"""The real `cloak_jax.policy.Policy` (debug model) behind the server, driven by openpi's own
client with DROID-shaped observations in both wrist-image forms: the replies are what
`Policy.infer` gives in-process for the same inputs, and the 224 form is masked for the frame
received (the native frame's mask, pixel for pixel). One policy, compiled once for the module
(its first call is most of this file's time); the source robot as target keeps retargeting out
of the compile (the server passes a target's qpos through unchanged either way)."""

from __future__ import annotations

import os
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import HW, check_load, openpi_client, run_load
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


def _replay(policy, reqs):
    """The replies one connection would get alone: reset, then Policy.infer in order (joint_position)."""
    policy.reset()
    out = []
    for r in reqs:
        q = np.asarray(policy.target.qpos(r[ob.JOINTS], float(r[ob.GRIPPER][0])))
        o = policy.infer({"wrist": r[ob.WRIST], "exterior": r[ob.EXTERIOR], "qpos": q, "prompt": r[ob.PROMPT]})
        out.append(np.c_[o.arm, o.gripper])
    return out


def _requests(policy, seed, n):
    rs = np.random.default_rng(seed)
    t = policy.target
    return [droid_observation(rs.integers(0, 256, HW + (3,), dtype=np.uint8), rs.integers(0, 256, HW + (3,), dtype=np.uint8),
                              t.arm_home() + rs.uniform(-0.2, 0.2, 7), float(rs.uniform(0.1, 0.9)), "pick up the red cube")
            for _ in range(n)]


def test_interleaved_connections_each_get_what_they_would_get_alone(policy):
    """Two clients taking turns: each connection's episode (noise key, call count, warm start) is put
    back before its request, so its replies equal its own requests replayed alone after reset()."""
    reqs = {c: _requests(policy, 20 + k, 3) for k, c in enumerate("ab")}
    with PolicyServer(policy, spec_from_policy(policy, wrist_hw=HW), port=0) as server:
        clients = {c: wcp.WebsocketClientPolicy("127.0.0.1", server.port) for c in "ab"}
        got = {c: [] for c in "ab"}
        for i in range(3):
            for c in "ab":
                got[c].append(clients[c].infer(reqs[c][i])["actions"])
    for c in "ab":
        for rep, want in zip(got[c], _replay(policy, reqs[c])):
            np.testing.assert_array_equal(rep, want)
    assert not np.array_equal(got["a"][1], got["a"][2])  # later calls sample other noise


def test_stock_droid_client_chunk_joint_velocity_10_steps(policy):
    """openpi's examples/droid/main.py asserts actions.shape == (10, 8) in DROID's joint-velocity
    space: chunk_len=10 gives it that for any model horizon (debug: 4, held at the last target)."""
    spec = spec_from_policy(policy, wrist_hw=HW, action_space="joint_velocity", chunk_len=10)
    req = _requests(policy, 30, 1)[0]
    with PolicyServer(policy, spec, port=0) as server:
        client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
        meta = client.get_server_metadata()
        rep = client.infer(req)
    H = policy.model_config.action_horizon
    assert rep["actions"].shape == (10, 8) and meta["action_horizon"] == 10 and meta["model_action_horizon"] == H
    want = _replay(policy, [req])[0]  # [H, 8] joint targets + g
    arm = req[ob.JOINTS] + np.cumsum(rep["actions"][:, :7] * spec.max_joint_delta, axis=0)
    np.testing.assert_allclose(arm[:H], want[:, :7], atol=1e-6)  # float32 targets, summed back
    np.testing.assert_allclose(arm[H:], np.repeat(want[-1:, :7], 10 - H, axis=0), atol=1e-6)
    np.testing.assert_array_equal(rep["actions"][:, 7], np.r_[want[:, 7], np.repeat(want[-1, 7], 10 - H)])


def test_load_4_clients_against_the_debug_policy(policy):
    """The issue's load against the real debug-model Policy: 4 openpi clients, none of their requests
    lost or answered out of order (each client's replies equal its requests replayed alone), health
    answered throughout, peak memory flat. CI sends 60 requests per client (the stub server's test
    sends the full 250, tests/serving/test_server.py); CLOAK_LOAD_REQUESTS=250 runs the issue's 4 x
    250 here (docs/benchmarks.md, "Policy server", records that run)."""
    n_clients, n_req = 4, int(os.environ.get("CLOAK_LOAD_REQUESTS", "60"))
    reqs = {c: _requests(policy, 40 + c, 5) for c in range(n_clients)}  # 5 frames per client, cycled
    arms = {c: [reqs[c][0][ob.JOINTS] + np.r_[1e-3 * i, np.zeros(6)] for i in range(n_req)] for c in range(n_clients)}
    got = {c: [None] * n_req for c in range(n_clients)}

    def make(c, i):
        return dict(reqs[c][i % 5], **{ob.JOINTS: arms[c][i]})

    def check(c, i, req, rep):
        got[c][i] = rep["actions"]

    with PolicyServer(policy, spec_from_policy(policy, wrist_hw=HW), port=0) as server:
        result = run_load(server, n_clients, n_req, 25, make, check)
        check_load(server, result, n_clients * n_req)
    assert all(r is not None for c in got for r in got[c])
    c = 3  # one client replayed in-process (250 calls): its replies, interleaved with 3 others, are its own
    want = _replay(policy, [make(c, i) for i in range(n_req)])
    for i in range(n_req):
        np.testing.assert_array_equal(got[c][i], want[i], err_msg=f"client {c} request {i}")
    for c in range(3):  # the others: no reply repeated (each request's own)
        assert len({r.tobytes() for r in got[c]}) == n_req


def test_a_simulated_episode_through_the_server_equals_it_in_process(policy):
    """cloak_jax.serving.client.RemotePolicy: the same trial run against the server and against the
    Policy itself takes the same actions at every step (the wire path adds nothing)."""
    from cloak_jax.serving.client import RemotePolicy
    from cloak_jax.sim import trials
    from cloak_jax.sim.env import SimEnv
    from cloak_jax.sim.rollout import Batch, run_batch

    trial = trials.standard("validation")[0]

    def episode(p):
        steps = []
        env = SimEnv(policy.target, trial)
        try:
            rec = run_batch([env], Batch([p]), 4, 12, on_step=lambda e, q: steps.append(np.array(q)))[0]
        finally:
            env.close()
        return rec, np.stack(steps)

    with PolicyServer(policy, spec_from_policy(policy), port=0) as server:
        remote = RemotePolicy(f"ws://127.0.0.1:{server.port}")
        got, q_remote = episode(remote)
        remote.close()
    want, q_local = episode(policy)
    assert got["stages"] == want["stages"] and got["steps"] == want["steps"] == 12
    np.testing.assert_allclose(q_remote, q_local, atol=1e-6)
    assert np.abs(np.diff(q_local, axis=0)).max() > 0  # it moved
