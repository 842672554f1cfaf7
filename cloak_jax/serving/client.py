"""cloak-jax's own client for the policy server (same protocol as openpi's `WebsocketClientPolicy`).

    from cloak_jax.serving.client import PolicyClient, droid_observation
    with PolicyClient("ws://gpu-host:8000", api_key=None) as client:
        client.metadata                      # target, action layout, horizon, image sizes
        reply = client.infer(droid_observation(wrist, exterior, arm_q, g, "pick up the cube"))
        reply["actions"], reply["chunk_tip_err"]
        client.reset()                       # a new episode on the same connection

It adds to openpi's client: `reset()` (the server's `{"reset": True}` request), a timeout, the
server's error text as `ServerError`, and `records(dir)` to read back a `--record` directory.

`RemotePolicy(uri)` puts a server behind the `Policy` interface the simulator's episode loop uses
(`reset()`, `infer(obs).actions` [H, nq]): `experiments/evaluate.py --server ws://...` runs the
closed-loop table through the wire, one connection (one episode) per environment.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterator

import numpy as np
import websockets.sync.client

from cloak_jax.serving import observation as ob
from cloak_jax.serving import wire
from cloak_jax.serving.actions import RESET


class ServerError(RuntimeError):
    """The server refused a request or failed on it; the message is the server's text."""


def droid_observation(wrist: np.ndarray, exterior: np.ndarray, arm_q, g: float, prompt: str,
                      qpos=None) -> dict:
    """The request openpi's DROID client sends (uint8 images [h, w, 3], arm joints [na] in rad,
    gripper g in [0, 1] with 0 = open), plus the full qpos [nq] if given (the hand)."""
    obs = {ob.EXTERIOR: np.asarray(exterior), ob.WRIST: np.asarray(wrist),
           ob.JOINTS: np.asarray(arm_q, np.float64), ob.GRIPPER: np.asarray([g], np.float64), ob.PROMPT: prompt}
    if qpos is not None:
        obs[ob.QPOS] = np.asarray(qpos, np.float64)
    return obs


class PolicyClient:
    """A connection to a `cloak_jax.serving` (or openpi) policy server."""

    def __init__(self, uri: str = "ws://127.0.0.1:8000", *, api_key: str | None = None,
                 timeout: float | None = 60.0):
        """uri: ws://host:port (wss:// for TLS); a bare host:port gets ws://. timeout: s to wait for
        a reply (None: forever)."""
        self.uri = uri if uri.startswith("ws") else f"ws://{uri}"
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.timeout = timeout
        # entered by hand: the connection outlives this call (websockets 17 wants connect() entered)
        self._ws = websockets.sync.client.connect(self.uri, compression=None, max_size=None,
                                                  additional_headers=headers, open_timeout=timeout).__enter__()
        self.metadata = self._recv()

    def _recv(self):
        try:
            data = self._ws.recv(timeout=self.timeout)
        except websockets.ConnectionClosed as e:
            raise ServerError(f"the server closed the connection: {e}") from None
        if isinstance(data, str):
            raise ServerError(data)
        return wire.unpackb(data)

    def infer(self, obs: dict) -> dict:
        """One request -> its reply (ServerError with the server's message on a refusal)."""
        self._ws.send(wire.packb(obs))
        return self._recv()

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (the policy forgets its warm start; seed: its noise seed)."""
        msg = {RESET: True} if seed is None else {RESET: True, "seed": int(seed)}
        if self.infer(msg) != {RESET: True}:
            raise ServerError("the server did not acknowledge the reset: is it a cloak-jax server?")

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclasses.dataclass(frozen=True)
class RemoteOutput:
    actions: np.ndarray  # [H, nq] the target's qpos targets (the reply's qpos_actions)
    reply: dict  # the whole reply (actions in the server's action space, tip residuals, timing)


class RemotePolicy:
    """A policy server behind the `Policy` interface of the simulator's episode loop: `reset()` starts
    a new episode on this connection, `infer(obs)` sends obs ("wrist", "exterior" uint8 frames,
    "qpos" [nq] the target's full qpos, "prompt") as the request keys (the full qpos in
    `observation/qpos`) and returns the reply's `qpos_actions` as `actions`."""

    needs_images = True

    def __init__(self, uri: str, *, api_key: str | None = None, timeout: float | None = 600.0):
        self.client = PolicyClient(uri, api_key=api_key, timeout=timeout)
        self.metadata = self.client.metadata
        self.target = self.metadata.get("target")

    def reset(self) -> None:
        self.client.reset()

    def infer(self, obs: dict) -> RemoteOutput:
        msg = {ob.WRIST: np.asarray(obs["wrist"]), ob.EXTERIOR: np.asarray(obs["exterior"]),
               ob.QPOS: np.asarray(obs["qpos"], np.float64), ob.PROMPT: obs["prompt"]}
        r = self.client.infer(msg)
        return RemoteOutput(np.asarray(r["qpos_actions"], np.float64), r)

    def close(self) -> None:
        self.client.close()


def records(record_dir: str | Path) -> Iterator[tuple[str, int, dict, dict | str]]:
    """(connection, index, request, reply or error text) of a server's `record_dir`, in order."""
    for d in sorted(Path(record_dir).glob("conn*")):
        for req in sorted(d.glob("*.request.msgpack")):
            stem = req.name.split(".")[0]
            resp, err = d / f"{stem}.response.msgpack", d / f"{stem}.error.txt"
            out = wire.unpackb(resp.read_bytes()) if resp.exists() else err.read_text()
            yield d.name, int(stem), wire.unpackb(req.read_bytes()), out


__all__ = ["PolicyClient", "RemoteOutput", "RemotePolicy", "ServerError", "droid_observation", "records"]
