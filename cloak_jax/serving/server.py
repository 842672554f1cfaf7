"""A websocket policy server speaking openpi's protocol: a deployed Cloak policy for robots far away.

openpi's `WebsocketClientPolicy` (PyPI `openpi-client` 0.1.2) drives it unchanged. The protocol
follows openpi's `websocket_policy_server.py`, `msgpack_numpy.py`, `websocket_client_policy.py` and
`examples/droid/main.py` as of openpi commit 326195c (read, not copied):

  1. connect to ws://host:port (no compression; with `--api-key`, the header
     `Authorization: Api-Key <key>`, else the connection is closed at once with code 1008 and a
     reason saying so)
  2. the server sends one binary frame first: the metadata (`cloak_jax.serving.actions.metadata`:
     target, action layout, horizon, image sizes, the keys it reads)
  3. each binary frame a client sends is one observation (`cloak_jax.serving.observation`); the
     reply is one binary frame (`cloak_jax.serving.actions` keys) with
       server_timing  {infer_ms: decode + adapter + policy + reply build (ms; openpi's name),
                       decode_ms, queue_ms (waiting for the model), adapt_ms, prev_total_ms: the
                       previous request of this connection, receipt to sent (from the 2nd on)}
       policy_timing  {infer_ms: the `Policy.infer` call, and <part>_ms for each step of its
                       `last_timing` (`cloak_jax.policy.runtime.TIMING_PARTS`: trg2src, mask,
                       model, src2trg, ...) when the policy keeps one}
  4. an error (bad input, a failure) is sent as a **text** frame with the message, then the
     connection is closed with 1011 (1009 for an oversized request), as openpi does; openpi's
     client raises RuntimeError with the message. The server keeps serving other connections.

Encoding: msgpack with openpi's numpy maps (`cloak_jax.serving.wire`). `GET /healthz` answers
200 "OK\\n" (no key needed), also while the model runs.

Episodes (`reset`): a new connection starts a new episode (the policy's warm start is forgotten
and its noise key restarted); so does the request `{"reset": True}` (optionally `"seed": int`),
answered with `{"reset": True}`. Several connections may be open: their requests wait in one
queue (first come, first served) and the model runs one at a time on one worker thread, off the
event loop. Each connection keeps its own episode: when the model switches to another
connection's request, the policy gets that connection's episode back (`Policy.episode`: its noise
key and call count, and its trg2src warm start). So each connection gets exactly the outputs of
`Policy.infer` called in sequence after `reset()`, interleaved with others or alone.

`record_dir`: every request and reply (msgpack bytes, as sent) is saved as
`<dir>/conn<NNNN>/<NNNNNN>.{request,response}.msgpack` (an error as `.error.txt`), for replay with
`cloak_jax.serving.client.records`.

Security: binds 127.0.0.1 by default. A non-loopback address without an API key warns.
`max_request_bytes`: requests above it are refused with a message; websockets itself drops a
frame above 4x the limit (or limit + 1 MiB) before reading it whole (close code 1009).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import hmac
import http
import ipaddress
import itertools
import logging
import signal
import threading
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import websockets
import websockets.asyncio.server as ws_server
from websockets.frames import CloseCode
from websockets.protocol import State

from cloak_jax.serving import actions, wire
from cloak_jax.serving.observation import ObservationError, ServingSpec, policy_observation

logger = logging.getLogger(__name__)

INTERNAL_ERROR_REASON = "Internal server error. Traceback included in previous frame."
BAD_REQUEST_REASON = "Bad request. Message in previous frame."
AUTH_REASON = "missing or wrong API key: send the header Authorization: Api-Key <key>"


def non_loopback_warning(host: str, api_key: str | None) -> str | None:
    """The warning for binding `host` without a key, or None (loopback, or a key set)."""
    if api_key:
        return None
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost
        loopback = False
    if loopback:
        return None
    return (f"serving on {host!r} without an API key: anyone who reaches this port can drive the robot; "
            "pass --api-key KEY (clients send Authorization: Api-Key KEY) or bind 127.0.0.1 behind an SSH tunnel")


@dataclasses.dataclass(eq=False)
class _Connection:
    """One client's episode state (the server docstring's "Episodes")."""

    id: int
    ws: Any
    episode: Any = None  # its `Policy.episode` handle (None: not started; the next request resets)
    seed: int | None = None  # noise seed of its episode (None: the policy's)
    n: int = 0  # requests answered
    prev_total_ms: float | None = None


class _Failure:
    """A request that failed: the text to send and the close code."""

    def __init__(self, text: str, code: int, reason: str):
        self.text, self.code, self.reason = text, code, reason


class PolicyServer:
    """Serves `policy` (a `cloak_jax.policy.Policy`, or anything with its `infer`, `reset` and
    `episode` property: the handle the server keeps per connection)."""

    def __init__(self, policy: Any, spec: ServingSpec, *, host: str = "127.0.0.1", port: int = 8000,
                 api_key: str | None = None, max_request_bytes: int | None = None,
                 record_dir: str | Path | None = None):
        """spec: the target and shapes (`cloak_jax.serving.spec_from_policy(policy)`). port 0: any
        free port (read `.port` once started). api_key: required of clients when set.
        max_request_bytes: None = no limit (openpi's). record_dir: save requests and replies."""
        if max_request_bytes is not None and max_request_bytes < 1:
            raise ValueError(f"max_request_bytes must be positive or None, got {max_request_bytes}")
        self.policy, self.spec = policy, spec
        self.host, self.port = host, int(port)
        self._api_key = api_key or None
        self.max_request_bytes = max_request_bytes
        self.record_dir = None if record_dir is None else Path(record_dir)
        if self.record_dir is not None and any(self.record_dir.glob("conn*")):
            raise ValueError(f"record_dir {self.record_dir} already holds a recording (conn* folders): a new one "
                             f"would overwrite it; give another --record DIR or empty it")
        self.metadata = actions.metadata(spec)
        self._metadata_bytes = wire.packb(self.metadata)
        self.stats = {"connections": 0, "closed": 0, "requests": 0, "errors": 0, "dropped": 0}  # counters (read any time)
        self._stats_lock = threading.Lock()  # the event loop and the worker both count
        self._ids = itertools.count()
        self._owner: _Connection | None = None  # whose episode the policy holds now (worker thread only)
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ running

    def serve_forever(self) -> None:
        """Serve in this thread until interrupted (Ctrl-C or SIGTERM: open connections get 1001)."""
        try:
            asyncio.run(self._main(None))
        except KeyboardInterrupt:
            logger.info("stopped")

    def start(self) -> "PolicyServer":
        """Serve on a background thread (tests, benchmarks); returns once listening. `stop()` ends it."""
        ready, failed = threading.Event(), []

        def run():
            try:
                asyncio.run(self._main(ready))
            except BaseException as e:  # noqa: BLE001  (reported to the starting thread)
                failed.append(e)
                ready.set()

        self._thread = threading.Thread(target=run, name="policy-server", daemon=True)
        self._thread.start()
        ready.wait()
        if failed:
            raise failed[0]
        return self

    def stop(self) -> None:
        """Stop a server started with `start()` (open connections are closed with 1001)."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    async def _main(self, ready: threading.Event | None) -> None:
        msg = non_loopback_warning(self.host, self._api_key)
        if msg:
            logger.warning(msg)
            warnings.warn(msg, stacklevel=2)
        limit = self.max_request_bytes
        ws_limit = None if limit is None else max(4 * limit, limit + 2**20)
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.get_running_loop().create_future()
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        if ready is None and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):  # serve_forever: stop cleanly
                self._loop.add_signal_handler(sig, lambda: self._stop.done() or self._stop.set_result(None))
        try:
            async with ws_server.serve(self._handler, self.host, self.port, compression=None, max_size=ws_limit,
                                       process_request=self._process_request) as server:
                self.port = server.sockets[0].getsockname()[1]
                logger.info("serving %s on ws://%s:%d (metadata %s)", self.spec.target.name, self.host, self.port,
                            {k: self.metadata[k] for k in ("action_space", "action_horizon", "image_size")})
                if ready is not None:
                    ready.set()
                await self._stop
        finally:
            self._executor.shutdown(wait=True)
            logger.info("stopped after %s", self.stats)

    def _count(self, key: str) -> None:
        with self._stats_lock:
            self.stats[key] += 1

    # ------------------------------------------------------------------ the protocol

    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def _authorized(self, ws) -> bool:
        if self._api_key is None:
            return True
        got = ws.request.headers.get("Authorization", "")
        return hmac.compare_digest(got.encode(), f"Api-Key {self._api_key}".encode())

    async def _handler(self, ws) -> None:
        if not self._authorized(ws):
            logger.warning("refused %s: %s", ws.remote_address, AUTH_REASON)
            await ws.close(CloseCode.POLICY_VIOLATION, AUTH_REASON)
            return
        conn = _Connection(next(self._ids), ws)
        self._count("connections")
        logger.info("connection %d from %s", conn.id, ws.remote_address)
        loop = asyncio.get_running_loop()
        try:
            await ws.send(self._metadata_bytes)
            while True:
                message = await ws.recv()
                t0 = time.perf_counter()
                result = self._refuse(message)
                if result is None:
                    result = await loop.run_in_executor(self._executor, self._work, conn, message, t0)
                if result is None:  # the client left while its request waited
                    return
                if isinstance(result, _Failure):
                    await ws.send(result.text)
                    await ws.close(result.code, result.reason)
                    return
                await ws.send(result)
                conn.prev_total_ms = 1e3 * (time.perf_counter() - t0)
        except websockets.ConnectionClosed as e:
            logger.info("connection %d closed (%s)", conn.id, e)
        finally:
            self._count("closed")
            logger.info("connection %d done after %d requests", conn.id, conn.n)

    def _refuse(self, message) -> _Failure | None:
        """Checks made on the event loop, before a request may queue for the model."""
        if isinstance(message, str):
            self._count("errors")
            return _Failure("bad request: a text frame; send msgpack bytes in binary frames "
                            "(openpi_client.msgpack_numpy.packb)", CloseCode.INTERNAL_ERROR, BAD_REQUEST_REASON)
        limit = self.max_request_bytes
        if limit is not None and len(message) > limit:
            self._count("errors")
            return _Failure(f"bad request: {len(message)} bytes, over this server's limit of {limit} bytes "
                            f"(--max-request-mb); send the images letterboxed to {self.spec.image_size} x "
                            f"{self.spec.image_size} (openpi_client.image_tools.resize_with_pad)",
                            CloseCode.MESSAGE_TOO_BIG, "Request too big. Message in previous frame.")
        return None

    def _work(self, conn: _Connection, message: bytes, t0: float) -> bytes | _Failure | None:
        """One request on the worker thread: decode, adapt, infer, reply, encode, record."""
        if conn.ws.state is not State.OPEN:
            self._count("dropped")
            logger.info("connection %d left; its queued request is dropped", conn.id)
            return None
        t_start = time.perf_counter()
        try:
            msg = wire.unpackb(message)
            t_dec = time.perf_counter()
            if isinstance(msg, dict) and msg.get(actions.RESET) is True:
                seed = msg.get("seed")
                if seed is not None and not isinstance(seed, int):
                    raise ObservationError(f"reset seed must be an int, got {type(seed).__name__}")
                conn.episode, conn.seed = None, seed
                if self._owner is conn:
                    self._owner = None  # the next request resets the policy
                reply = {actions.RESET: True}
            else:
                obs, info = policy_observation(msg, self.spec)
                if conn.episode is None:  # a new episode
                    self.policy.reset(seed=conn.seed)
                    conn.episode, self._owner = self.policy.episode, conn
                elif self._owner is not conn:  # another connection ran last: this one's episode back
                    self.policy.episode, self._owner = conn.episode, conn
                t_adapt = time.perf_counter()
                out = self.policy.infer(obs)
                t_inf = time.perf_counter()
                conn.episode = self.policy.episode  # (infer advances it in place; kept explicit)
                reply = actions.reply(out, self.spec, info["arm"])
                t_end = time.perf_counter()
                timing = {"infer_ms": 1e3 * (t_end - t_start), "decode_ms": 1e3 * (t_dec - t_start),
                          "queue_ms": 1e3 * (t_start - t0), "adapt_ms": 1e3 * (t_adapt - t_dec)}
                if conn.prev_total_ms is not None:
                    timing["prev_total_ms"] = conn.prev_total_ms
                reply["server_timing"] = timing
                parts = getattr(self.policy, "last_timing", None) or {}
                reply["policy_timing"] = {"infer_ms": 1e3 * (t_inf - t_adapt),
                                          **{f"{k}_ms": float(v) for k, v in parts.items() if k != "total"}}
            data = wire.packb(reply)
        except (ObservationError, ValueError) as e:  # WireError is a ValueError; so are Policy's own checks
            self._count("errors")
            logger.info("connection %d: bad request: %s", conn.id, e)
            self._record(conn, message, None, f"bad request: {e}")
            return _Failure(f"bad request: {e}", CloseCode.INTERNAL_ERROR, BAD_REQUEST_REASON)
        except Exception:  # noqa: BLE001  (openpi: the traceback to the client, the server goes on)
            self._count("errors")
            text = traceback.format_exc()
            logger.error("connection %d: %s", conn.id, text)
            self._owner = None  # the next request puts its connection's episode back (infer updates it only at the end)
            self._record(conn, message, None, text)
            return _Failure(text, CloseCode.INTERNAL_ERROR, INTERNAL_ERROR_REASON)
        self._record(conn, message, data, None)
        conn.n += 1
        self._count("requests")
        return data

    def _record(self, conn: _Connection, request: bytes, response: bytes | None, error: str | None) -> None:
        if self.record_dir is None:
            return
        d = self.record_dir / f"conn{conn.id:04d}"
        d.mkdir(parents=True, exist_ok=True)
        stem = d / f"{conn.n:06d}"
        stem.with_suffix(".request.msgpack").write_bytes(request)
        if error is None:
            stem.with_suffix(".response.msgpack").write_bytes(response)
        else:
            stem.with_suffix(".error.txt").write_text(error)


__all__ = ["AUTH_REASON", "BAD_REQUEST_REASON", "INTERNAL_ERROR_REASON", "PolicyServer", "non_loopback_warning"]
