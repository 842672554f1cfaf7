"""Shared pieces of the serving tests: a stub policy with the `Policy` interface, servers, requests."""

from __future__ import annotations

import collections
import resource
import threading
import time
import types
import urllib.request

import numpy as np
import pytest

from cloak_jax import robots
from cloak_jax.serving import PolicyServer, ServingSpec
from cloak_jax.serving.client import droid_observation

HW = (180, 320)  # DROID's wrist / exterior frames


def openpi_client():
    """openpi's client modules, or a clean skip naming the install step."""
    return pytest.importorskip(
        "openpi_client.websocket_client_policy",
        reason="openpi-client is not installed: pip install --no-deps openpi-client==0.1.2 (it pins numpy<2; "
               "its code runs on numpy 2)")


class StubPolicy:
    """The `Policy` interface without a model: each chunk is a function of the observation it got
    (so a reply can be matched to its request), and every call is logged."""

    def __init__(self, target, horizon: int = 4, delay_s: float = 0.0):
        self.target, self.horizon, self.delay_s = target, horizon, delay_s
        self.calls = collections.deque(maxlen=8)  # the last observations (bounded: the load test's memory)
        self.n_calls, self.resets, self.restores = 0, [], []
        self.running = threading.Event()  # set while infer runs
        self._episode = None

    def reset(self, q_src=None, seed=None):
        self.resets.append((None if q_src is None else np.array(q_src), seed))
        self._episode = {"seed": seed, "calls": 0}

    @property
    def episode(self):
        return self._episode

    @episode.setter
    def episode(self, handle):
        self.restores.append(handle)
        self._episode = handle

    def infer(self, obs):
        self.running.set()
        try:
            if self.delay_s:
                time.sleep(self.delay_s)
            self.calls.append(obs)
            self.n_calls += 1
            self._episode["calls"] += 1
            q = np.asarray(obs["qpos"], np.float64)
            steps = np.arange(1, self.horizon + 1)[:, None]
            actions = q[None] + 1e-3 * steps  # [H, nq]
            arm = actions[:, np.asarray(self.target.arm_qadr)]
            return types.SimpleNamespace(actions=actions, arm=arm, gripper=np.full(self.horizon, 0.25),
                                         q_src=q, state_tip_err=0.0, chunk_tip_err=np.zeros(self.horizon))
        finally:
            self.running.clear()


@pytest.fixture(scope="session")
def umi():
    return robots.load("franka_umi")


@pytest.fixture
def stub_server(umi):
    """A started server around a fresh StubPolicy (loopback, any free port); `make(**kw)` for options."""
    servers = []

    def make(delay_s: float = 0.0, action_space: str = "joint_position", **kw):
        policy = StubPolicy(umi, delay_s=delay_s)
        spec = ServingSpec(target=umi, image_size=224, action_horizon=policy.horizon, wrist_native_hw=HW,
                           action_space=action_space, source="franka_robotiq", variant="cloak")
        server = PolicyServer(policy, spec, port=0, **kw).start()
        servers.append(server)
        return server, policy

    yield make
    for s in servers:
        s.stop()


def request(rs: np.random.Generator, target, form: str = "native", prompt: str = "pick up the red cube", arm=None):
    """A DROID-shaped request: 'native' 180 x 320 frames or '224' (the client's resize_with_pad)."""
    wrist = rs.integers(0, 256, HW + (3,), dtype=np.uint8)
    exterior = rs.integers(0, 256, HW + (3,), dtype=np.uint8)
    if form == "224":
        from openpi_client import image_tools

        wrist, exterior = image_tools.resize_with_pad(wrist, 224, 224), image_tools.resize_with_pad(exterior, 224, 224)
    arm = target.arm_home() + rs.uniform(-0.2, 0.2, len(target.arm_joints)) if arm is None else arm
    return droid_observation(wrist, exterior, arm, float(rs.uniform(0.1, 0.9)), prompt)


def healthz(port: int) -> tuple[int, float]:
    """(HTTP status, seconds) of one GET /healthz."""
    t0 = time.perf_counter()
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
        assert r.read() == b"OK\n"
        return r.status, time.perf_counter() - t0


def run_load(server, n_clients: int, n_req: int, warm: int, make_request, check) -> dict:
    """n_clients openpi clients, each sending n_req requests in sequence (`make_request(c, i)`; each
    reply goes to `check(c, i, req, reply)`, which returns an error string or None), while a poller
    hits /healthz. Returns {"errors", "health": [(status, requests served then)], "growth_mb": the
    process's peak-RSS growth after every client passed request `warm`}."""
    from openpi_client import websocket_client_policy as wcp

    errors, health, peaks = [], [], {}
    barrier = threading.Barrier(n_clients + 1)

    def run(c: int):
        try:
            client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
            for i in range(n_req):
                if i == warm:
                    barrier.wait(300)
                req = make_request(c, i)
                err = check(c, i, req, client.infer(req))
                if err:
                    errors.append(f"client {c} request {i}: {err}")
        except Exception as e:  # noqa: BLE001
            errors.append(f"client {c}: {e!r}")
            barrier.abort()

    def poll(stop):
        while not stop.is_set():
            try:
                status, _ = healthz(server.port)
            except Exception as e:  # noqa: BLE001  (a timed-out health check is a failure to report, not a dead poller)
                errors.append(f"health check: {e!r}")
                status = None
            health.append((status, server.stats["requests"]))  # how far the load was when it answered
            time.sleep(0.02)

    threads = [threading.Thread(target=run, args=(c,)) for c in range(n_clients)]
    stop = threading.Event()
    poller = threading.Thread(target=poll, args=(stop,))
    for t in threads:
        t.start()
    poller.start()
    try:
        barrier.wait(600)  # every client past its warm-up: the peak memory from here on must stay put
    except threading.BrokenBarrierError:
        pass  # a client failed: its error is reported
    peaks["warm"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for t in threads:
        t.join()
    stop.set()
    poller.join()
    peaks["end"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"errors": errors, "health": health, "growth_mb": (peaks["end"] - peaks["warm"]) / 1024}  # kB on Linux


def check_load(server, result: dict, n_total: int, max_growth_mb: float = 40.0) -> None:
    """What the 4 x 250 load must show: no error, every request answered once, health answered
    throughout (at many points of the run, not queued behind it), peak memory flat."""
    assert not result["errors"], result["errors"][:5]
    assert server.stats["requests"] == n_total and server.stats["errors"] == 0 and server.stats["dropped"] == 0
    health = result["health"]
    assert health and all(s == 200 for s, _ in health)
    # no wall-clock bound: a loaded 2-core CI box can stall any one reply for seconds
    during = {n for _, n in health if 0 < n < n_total}
    assert len(during) >= 5, f"health was answered at only {sorted(during)} of {n_total} requests"
    assert result["growth_mb"] < max_growth_mb, f"peak memory grew {result['growth_mb']:.1f} MB under load"


def pytest_configure(config):
    # openpi-client 0.1.2 opens its connection without a `with` block, which websockets 17 flags
    # (works; websockets < 18 is pinned for it)
    config.addinivalue_line("filterwarnings",
                            "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
