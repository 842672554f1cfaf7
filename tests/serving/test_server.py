"""The server's protocol with openpi's own client, against a stub policy (fast): metadata, replies
matched to requests, every refusal with its message and the server still serving, API keys, the
size limit, clients that leave mid-request, health checks during inference, episodes, recording,
and the 4 x 250 load. The real `Policy` end to end: test_real_policy.py."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import websockets
import websockets.sync.client
from conftest import check_load, healthz, openpi_client, request, run_load

from cloak_jax.serving import non_loopback_warning, packb, unpackb
from cloak_jax.serving import observation as ob
from cloak_jax.serving.client import PolicyClient, ServerError, records
from cloak_jax.serving.server import AUTH_REASON

wcp = openpi_client()


_healthz = healthz  # (the name the tests below use)


def _expected(umi, req):
    """The stub's chunk for a request: the target's qpos + 1e-3 per step (float32 qpos)."""
    q = np.asarray(umi.qpos(req[ob.JOINTS], float(req[ob.GRIPPER][0])), np.float64)
    return q[np.asarray(umi.arm_qadr)][None] + 1e-3 * np.arange(1, 5)[:, None]


def test_openpi_client_reads_the_metadata_and_gets_its_own_chunk_back(stub_server, umi):
    server, policy = stub_server()
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    meta = client.get_server_metadata()
    assert meta["target"] == "franka_umi" and meta["action_horizon"] == 4 and meta["image_size"] == [224, 224]
    assert len(meta["action_layout"]) == 8 and meta["wrist_224_band_rows"] == [49, 175]
    rs = np.random.default_rng(0)
    for i, form in enumerate(["native", "224", "native"]):
        req = request(rs, umi, form)
        rep = client.infer(req)
        assert rep["actions"].shape == (4, 8) and rep["qpos_actions"].shape == (4, umi.nq)
        np.testing.assert_allclose(rep["actions"][:, :7], _expected(umi, req), atol=1e-6)
        np.testing.assert_array_equal(rep["actions"][:, 7], 0.25)
        assert rep["chunk_tip_err"].shape == (4,) and rep["state_tip_err"] == 0.0
        st = rep["server_timing"]
        assert {"infer_ms", "decode_ms", "queue_ms", "adapt_ms"} <= set(st) and ("prev_total_ms" in st) == (i > 0)
        assert rep["policy_timing"]["infer_ms"] >= 0
        wrist = policy.calls[-1]["wrist"]
        if form == "224":  # the band of the letterboxed frame, cropped: 126 x 224
            np.testing.assert_array_equal(wrist, req[ob.WRIST][49:175])
        else:
            np.testing.assert_array_equal(wrist, req[ob.WRIST])
        np.testing.assert_array_equal(policy.calls[-1]["exterior"], req[ob.EXTERIOR])
    assert len(policy.resets) == 1  # one connection, one episode


def test_droids_joint_velocity_action_space_for_openpis_stock_droid_client(stub_server, umi):
    server, _ = stub_server(action_space="joint_velocity")
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    meta = client.get_server_metadata()
    assert meta["action_space"] == "joint_velocity" and meta["action_layout"][0] == "panda_joint1/velocity"
    req = request(np.random.default_rng(9), umi)
    rep = client.infer(req)
    # DROID's controller: each 15 Hz step moves a joint by v * 0.2 rad from where it is
    arm = np.asarray(umi.qpos(req[ob.JOINTS], 0.0))[:7]
    np.testing.assert_allclose(arm + np.cumsum(0.2 * rep["actions"][:, :7], axis=0), _expected(umi, req), atol=1e-6)
    np.testing.assert_array_equal(rep["actions"][:, 7], 0.25)  # the gripper stays a position
    assert rep["velocity_saturated"].tolist() == [False] * 4


def test_bad_requests_are_answered_with_a_message_and_the_server_keeps_serving(stub_server, umi):
    server, policy = stub_server()
    rs = np.random.default_rng(1)
    good = request(rs, umi)
    nan = dict(good, **{ob.JOINTS: np.r_[good[ob.JOINTS][:6], np.nan]})
    cases = {
        "missing key": ({k: v for k, v in good.items() if k != ob.EXTERIOR}, "lacks \\['observation/exterior"),
        "wrong dtype": (dict(good, **{ob.WRIST: good[ob.WRIST].astype(np.float32)}), "float32\\[180, 320, 3\\]"),
        "batch axis": (dict(good, **{ob.WRIST: good[ob.WRIST][None]}), "no batch axis"),
        "wrong shape": (dict(good, **{ob.JOINTS: good[ob.JOINTS][:6]}), "expected 7 numbers"),
        "NaN joints": (nan, "NaN or inf at \\[6\\]"),
        "image size": (dict(good, **{ob.WRIST: np.zeros((200, 200, 3), np.uint8)}), "200 x 200: unsupported size"),
        "portrait": (dict(good, **{ob.WRIST: np.zeros((320, 180, 3), np.uint8)}), "unsupported size"),
        "prompt type": (dict(good, prompt=7), "prompt must be a non-empty str, got int"),
        "gripper range": (dict(good, **{ob.GRIPPER: np.array([3.0])}), "g in \\[0, 1\\]"),
        "not a dict": ([1, 2], "a request is a dict"),
    }
    for name, (req, msg) in cases.items():
        client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
        with pytest.raises(RuntimeError, match=msg):
            client.infer(req)
        with pytest.raises(websockets.ConnectionClosedError) as e:  # then closed with 1011, as openpi does
            client.infer(good)
        assert e.value.rcvd.code == 1011, name
    for frame, msg in [(b"\xc1 not msgpack", "not a msgpack message"), ("a text frame", "binary frames"),
                       (packb({"x": {b"__ndarray__": True, b"data": b"123", b"dtype": "<f4", b"shape": [2]}}),
                        "needs 8 bytes, got 3")]:
        with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None) as ws:
            ws.recv()
            ws.send(frame)
            reply = ws.recv()
            assert isinstance(reply, str) and msg in reply, reply
    assert policy.n_calls == 0 and server.stats["errors"] == len(cases) + 3
    rep = wcp.WebsocketClientPolicy("127.0.0.1", server.port).infer(good)  # still serving
    np.testing.assert_allclose(rep["actions"][:, :7], _expected(umi, good), atol=1e-6)
    assert _healthz(server.port)[0] == 200


def test_an_api_key_is_required_when_set_and_refused_with_a_reason(stub_server, umi):
    server, _ = stub_server(api_key="s3cret")
    for key in (None, "wrong"):
        with pytest.raises(websockets.ConnectionClosedError) as e:
            wcp.WebsocketClientPolicy("127.0.0.1", server.port, api_key=key)
        assert e.value.rcvd.code == 1008 and e.value.rcvd.reason == AUTH_REASON
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port, api_key="s3cret")
    assert client.infer(request(np.random.default_rng(2), umi))["actions"].shape == (4, 8)
    assert _healthz(server.port)[0] == 200  # health checks need no key
    with pytest.raises(ServerError, match="API key"):
        PolicyClient(f"127.0.0.1:{server.port}", api_key="wrong")


def test_binding_beyond_loopback_without_a_key_warns():
    for host in ("0.0.0.0", "192.168.1.5", "gpu-box.example.org", "::"):
        assert "without an API key" in non_loopback_warning(host, None)
        assert non_loopback_warning(host, "key") is None
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert non_loopback_warning(host, None) is None


def test_requests_over_the_size_limit_are_refused(stub_server, umi):
    server, policy = stub_server(max_request_bytes=320_000)
    rs = np.random.default_rng(3)
    small, big = request(rs, umi, "224"), request(rs, umi, "native")  # 301 kB, 346 kB
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    assert client.infer(small)["actions"].shape == (4, 8)
    with pytest.raises(RuntimeError, match="over this server's limit of 320000 bytes"):
        client.infer(big)
    huge = dict(small, **{ob.WRIST: np.zeros((720, 1280, 3), np.uint8)})  # > 4 x the limit: websockets drops it
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    with pytest.raises(websockets.ConnectionClosedError) as e:
        client.infer(huge)
    assert e.value.rcvd.code == 1009
    assert wcp.WebsocketClientPolicy("127.0.0.1", server.port).infer(small)["actions"].shape == (4, 8)
    assert policy.n_calls == 2


def test_a_client_leaving_mid_request_costs_nothing_but_its_request(stub_server, umi):
    server, policy = stub_server(delay_s=0.4)
    rs = np.random.default_rng(4)
    data = packb(request(rs, umi))
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None) as a:
        a.recv()
        a.send(data)  # runs ...
        assert policy.running.wait(5)
    # ... while a has gone; b queues behind it and leaves before its turn
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None) as b:
        b.recv()
        b.send(data)
        time.sleep(0.05)
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    assert client.infer(request(rs, umi))["actions"].shape == (4, 8)
    assert policy.n_calls == 2 and server.stats["dropped"] == 1  # a's ran (its reply had nowhere to go), b's not


def test_health_checks_answer_while_the_model_runs(stub_server, umi):
    server, policy = stub_server(delay_s=2.0)
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    t = threading.Thread(target=client.infer, args=(request(np.random.default_rng(5), umi),))
    t.start()
    assert policy.running.wait(5)
    status, _ = _healthz(server.port)
    assert status == 200 and policy.running.is_set()  # answered while infer still runs (no wall-clock bound)
    t.join()


def test_each_connection_is_an_episode_reset_also_on_request(stub_server, umi):
    server, policy = stub_server()
    rs = np.random.default_rng(6)
    a = PolicyClient(f"ws://127.0.0.1:{server.port}")
    a.infer(request(rs, umi))
    ra = a.infer(request(rs, umi))
    assert len(policy.resets) == 1 and policy.resets[0][0] is None
    a.reset(seed=5)
    a.infer(request(rs, umi))
    assert len(policy.resets) == 2 and policy.resets[1][0] is None and policy.resets[1][1] == 5
    b = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    b.infer(request(rs, umi))
    assert len(policy.resets) == 3 and policy.resets[2] == (None, None)  # a new connection: a new episode
    a.infer(request(rs, umi))  # back to a: its own episode, where it left off (no reset)
    assert len(policy.resets) == 3 and len(policy.restores) == 1
    assert policy.restores[0] is policy.episode and policy.episode == {"seed": 5, "calls": 2}  # a's own handle
    assert ra["actions"].shape == (4, 8)


def test_record_dir_keeps_every_request_and_reply(stub_server, umi, tmp_path):
    server, _ = stub_server(record_dir=tmp_path)
    rs = np.random.default_rng(7)
    reqs = [request(rs, umi), request(rs, umi, "224")]
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    reps = [client.infer(r) for r in reqs]
    with pytest.raises(RuntimeError):
        client.infer(dict(reqs[0], prompt=None))
    got = list(records(tmp_path))
    assert [(c, i) for c, i, _, _ in got] == [("conn0000", 0), ("conn0000", 1), ("conn0000", 2)]
    for (_, _, req, rep), r0, p0 in zip(got, reqs, reps):
        np.testing.assert_array_equal(req[ob.WRIST], r0[ob.WRIST])
        np.testing.assert_array_equal(rep["actions"], p0["actions"])
    assert isinstance(got[2][3], str) and "prompt" in got[2][3]
    with pytest.raises(ValueError, match="already holds a recording"):  # a second server would overwrite it
        stub_server(record_dir=tmp_path)


def test_load_4_clients_x_250_requests_none_lost_or_reordered_health_answered_memory_flat(stub_server, umi):
    server, policy = stub_server()
    n_clients, n_req = 4, 250
    home = umi.arm_home()
    bases = [request(np.random.default_rng(100 + c), umi) for c in range(n_clients)]

    def make(c, i):
        return dict(bases[c], **{ob.JOINTS: home + np.r_[0.01 * c, 1e-3 * i, np.zeros(5)]})  # which client, which request

    def check(c, i, req, rep):
        want = np.asarray(umi.qpos(req[ob.JOINTS], float(req[ob.GRIPPER][0])))[:7] + 1e-3
        return None if np.allclose(rep["actions"][0, :7], want, atol=1e-6) else "got the reply of another request"

    check_load(server, run_load(server, n_clients, n_req, 25, make, check), n_clients * n_req)
    assert policy.n_calls == n_clients * n_req


def test_the_serving_package_never_imports_training_code():
    code = ("import sys, cloak_jax.serving, cloak_jax.serving.client; "
            "bad = [m for m in sys.modules if m.startswith(('cloak_jax.train', 'cloak_jax.policy'))]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_our_client_speaks_the_same_protocol(stub_server, umi):
    server, _ = stub_server()
    with PolicyClient(f"127.0.0.1:{server.port}") as client:
        assert client.metadata["target"] == "franka_umi"
        rep = client.infer(request(np.random.default_rng(8), umi))
        assert rep["actions"].shape == (4, 8)
        with pytest.raises(ServerError, match="lacks"):
            client.infer({"prompt": "x"})
    assert unpackb(packb({"a": np.arange(3)}))["a"].tolist() == [0, 1, 2]


def test_evaluate_server_runs_the_simulator_through_the_wire(stub_server, tmp_path):
    """experiments/evaluate.py --server: the trials on the robot the server serves (one connection per
    environment), recorded like any run; another robot is refused before anything is written."""
    import importlib.util
    import json
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("evaluate", Path(__file__).parents[2] / "experiments" / "evaluate.py")
    evaluate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(evaluate)
    server, policy = stub_server()
    url = f"ws://127.0.0.1:{server.port}"
    out = tmp_path / "eval"
    with pytest.raises(SystemExit, match="serves franka_umi"):
        evaluate.main(["--server", url, "--embodiments", "franka_robotiq", "--out", str(out)])
    assert not out.exists()
    evaluate.main(["--server", url[len("ws://"):], "--tasks", "move", "--first", "1", "--max-steps", "12", "--batch", "2",
                   "--no-filmstrips", "--out", str(out)])
    rec = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert [(r["embodiment"], r["method"], r["steps"]) for r in rec] == [("franka_umi", "server_cloak", 12)]
    assert json.loads((out / "manifest.json").read_text())["server"]["target"] == "franka_umi"
    assert policy.n_calls == 3 and len(policy.resets) == 1  # 12 steps / 4 per chunk; one episode
    assert "wrist" in policy.calls[-1] and policy.calls[-1]["qpos"].shape == (policy.target.nq,)
    deadline = time.monotonic() + 10  # the evaluation closed its connections (the server sees it shortly)
    while server.stats["closed"] < server.stats["connections"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.stats["closed"] == server.stats["connections"] >= 2, server.stats
