"""Serve an exported policy over WebSocket: the model on a GPU machine, the arm on a laptop.

    python deploy/serve_policy.py --policy=exports/arm                 # 127.0.0.1:8765, token printed
    python deploy/serve_policy.py --policy=exports/arm --host=0.0.0.0 --token-file=token.txt
    python deploy/run_arm.py --policy=ws://gpu-box:8765 --token-file=token.txt ...

Security: binds to loopback unless --host says otherwise; every connection must present the
shared token (`Authorization: Bearer TOKEN` in the WebSocket handshake, compared in constant
time) or is refused with 401 before any message is read. For a remote GPU box, an SSH tunnel
(ssh -L 8765:localhost:8765 gpu-box) keeps the default loopback binding.
Messages are deploy/wire.py frames (JSON header + raw numpy bytes, no pickle):
  client -> server  {"type": "info"} | {"type": "reset", "new_task": bool}
                    | {"type": "infer", "instruction": str} + arrays image [, proprio]
  server -> client  {"type": "info", ...} | {"type": "ok"} | {"type": "error", "message": str}
                    | {"type": "result", "horizon": int, "timing": {...}} + arrays actions, mad,
                      cont, disc, confidence
Each reply to "infer" carries the server's timing (decode, policy, encode, total ms). Each
connection has its own ensembler state (one episode stream); inference is serialized with a lock.
"""

from __future__ import annotations

import argparse
import contextlib
import hmac
import http
import ipaddress
import os
import secrets
import socket
import sys
import threading
import time

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from deploy import wire  # noqa: E402
from evla_jax.export_runtime import PolicyStep  # noqa: E402

MAX_MESSAGE = 32 << 20


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


class PolicyServer:
    """`make_session()` -> an object with reset(new_task) and infer(image, instruction, proprio);
    `info`: what clients need to know (input_size, action_mode, chunk_len, name)."""

    def __init__(self, make_session, info: dict, token: str, host: str = "127.0.0.1", port: int = 8765):
        if not token or len(token) < 8:
            raise ValueError("the policy server needs a shared token of at least 8 characters "
                             "(--token, --token-file or $EVLA_POLICY_TOKEN)")
        self.make_session, self.info, self.token = make_session, dict(info), token
        self.host, self.port = host, port
        self._lock = threading.Lock()
        self._server = None
        self._thread = None

    def _authorize(self, connection, request):
        got = request.headers.get("Authorization", "")
        if not hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode()):
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong policy token\n")
        return None

    def _handle(self, ws):
        from websockets.exceptions import ConnectionClosed

        session = self.make_session()
        try:
            for message in ws:
                ws.send(self._reply(session, message))
        except ConnectionClosed:
            pass

    def _reply(self, session, message) -> bytes:
        t0 = time.perf_counter()
        try:
            meta, arrays = wire.decode(message)
            kind = meta.get("type")
            if kind == "info":
                return wire.encode({"type": "info", **self.info})
            if kind == "reset":
                session.reset(bool(meta.get("new_task", False)))
                return wire.encode({"type": "ok"})
            if kind != "infer":
                raise wire.WireError(f"unknown message type {kind!r}; use info, reset or infer")
            if "image" not in arrays or not isinstance(meta.get("instruction"), str):
                raise wire.WireError("infer needs an 'image' array and an 'instruction' string")
            t1 = time.perf_counter()
            with self._lock:
                ps = session.infer(arrays["image"], meta["instruction"], arrays.get("proprio"))
            t2 = time.perf_counter()
            arrays = {"actions": ps.actions, "mad": ps.mad, "cont": ps.cont, "disc": ps.disc,
                      "confidence": ps.confidence}
            timing = {"decode_ms": (t1 - t0) * 1e3, "policy_ms": (t2 - t1) * 1e3,
                      **{f"policy_{k}": v for k, v in ps.timing.items()},
                      "total_ms": (time.perf_counter() - t0) * 1e3}  # all but the reply's encoding
            return wire.encode({"type": "result", "horizon": int(ps.horizon), "timing": timing}, arrays)
        except Exception as e:  # report to the client, keep serving
            return wire.encode({"type": "error", "message": f"{type(e).__name__}: {e}"})

    def start(self) -> "PolicyServer":
        """Serve in a background thread (tests); `serve_forever` for the command line."""
        from websockets.sync.server import serve

        self._server = serve(self._handle, self.host, self.port, process_request=self._authorize,
                             max_size=MAX_MESSAGE, compression=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self):
        self.start()
        self.wait()

    def wait(self):
        """Block until `stop()` (from another thread) or Ctrl-C."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=0.5)  # a timed join lets Ctrl-C through

    def stop(self):
        if self._server is not None:
            self._server.shutdown()
            self._thread.join(timeout=5)
            self._server = None


class RemotePolicy:
    """The client side: the deploy loop's policy when --policy=ws://HOST:PORT."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 10.0):
        from websockets.sync.client import connect

        token = token or os.environ.get("EVLA_POLICY_TOKEN")
        if not token:
            raise ValueError(f"{url} needs the server's shared token: --token, --token-file or $EVLA_POLICY_TOKEN")
        self.url, self.timeout_s = url, timeout_s
        self._stack = contextlib.ExitStack()  # connect() is a context manager (websockets >= 17)
        try:
            self.ws = self._stack.enter_context(connect(
                url, additional_headers={"Authorization": f"Bearer {token}"}, max_size=MAX_MESSAGE,
                compression=None, open_timeout=timeout_s))
        except Exception as e:
            raise ConnectionError(f"cannot reach the policy server at {url}: {type(e).__name__}: {e} "
                                  f"(wrong token, server not running, or no tunnel?)") from e
        info = self._call({"type": "info"})[0]
        self.input_size, self.action_mode = int(info["input_size"]), info["action_mode"]
        self.chunk_len = int(info["chunk_len"])
        self.name = f"remote {url} ({info.get('name', '?')})"

    def _call(self, meta, arrays=None):
        self.ws.send(wire.encode(meta, arrays))
        reply_meta, reply_arrays = wire.decode(self.ws.recv(timeout=self.timeout_s))
        if reply_meta.get("type") == "error":
            raise RuntimeError(f"policy server {self.url}: {reply_meta.get('message')}")
        return reply_meta, reply_arrays

    def reset(self, new_task: bool = False):
        self._call({"type": "reset", "new_task": bool(new_task)})

    def infer(self, image, instruction, proprio=None) -> PolicyStep:
        t0 = time.perf_counter()
        arrays = {"image": np.asarray(image, np.uint8)}
        if proprio is not None:
            arrays["proprio"] = np.asarray(proprio, np.float32)
        meta, out = self._call({"type": "infer", "instruction": instruction}, arrays)
        total = (time.perf_counter() - t0) * 1e3
        server = meta.get("timing", {})
        timing = {"total_ms": total, "server_ms": server.get("total_ms", 0.0),
                  "network_ms": total - server.get("total_ms", 0.0), "server": server}
        return PolicyStep(actions=out["actions"], horizon=int(meta["horizon"]), mad=out["mad"],
                          cont=out["cont"], disc=out["disc"], confidence=out["confidence"], timing=timing)

    def close(self):
        self._stack.close()


def _token(a) -> tuple[str, bool]:
    if a.token:
        return a.token, False
    if a.token_file:
        return open(a.token_file).read().strip(), False
    if os.environ.get("EVLA_POLICY_TOKEN"):
        return os.environ["EVLA_POLICY_TOKEN"], False
    return secrets.token_urlsafe(24), True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="serve an exported EverydayVLA policy over WebSocket")
    p.add_argument("--policy", required=True, help="exported policy folder (python -m evla_jax.export)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--token", default=None)
    p.add_argument("--token-file", default=None)
    a = p.parse_args(argv)
    from evla_jax.export_runtime import ExportedPolicy

    token, generated = _token(a)
    if not is_loopback(a.host) and generated:
        print(f"refusing to listen on {a.host} with a generated token: pass --token-file (a secret you "
              f"share with the arm's laptop) to serve beyond loopback")
        return 2
    policy = ExportedPolicy.load(a.policy)
    info = {"input_size": policy.input_size, "action_mode": policy.action_mode,
            "chunk_len": policy.chunk_len, "name": f"{policy.manifest['model']['name']} {policy.ensembler}"}
    server = PolicyServer(policy.session, info, token, a.host, a.port).start()
    # server.port is the bound one: with --port=0 the OS picked it, and clients need to know it
    print(f"serving {a.policy} on ws://{a.host}:{server.port}" + (f"\ntoken: {token}" if generated else ""),
          flush=True)
    try:
        server.wait()
    except KeyboardInterrupt:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
