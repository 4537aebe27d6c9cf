"""Defects of issue 19 on the policy-server side: a wire header whose shape product overflows
int64 (and so matched nbytes=0) is a WireError, and `serve_policy --port=0` prints the port the OS
bound, which a client can then reach."""

from __future__ import annotations

import json
import re
import struct
import threading
import time
import types

import numpy as np
import pytest

from deploy import serve_policy, wire

from .conftest import HoverPolicy

TOKEN = "test-token-0123456789"


def frame_with(spec: dict, body: bytes = b"") -> bytes:
    h = json.dumps({"meta": {}, "arrays": {"x": spec}}).encode()
    return wire.MAGIC + struct.pack("<I", len(h)) + h + body


@pytest.mark.parametrize("shape", [[2**32, 2**32], [2**62, 4], [2**16] * 4])
def test_a_shape_whose_int64_product_wraps_is_a_wire_error(shape):
    assert int(np.prod(shape, dtype=np.int64)) * 4 == 0  # the old check's product: it wrapped to 0
    with pytest.raises(wire.WireError, match="shape .* and nbytes 0 disagree"):
        wire.decode(frame_with({"dtype": "float32", "shape": shape, "offset": 0, "nbytes": 0}))


def test_honest_sizes_still_decode():
    a = np.arange(6, dtype=np.int16).reshape(2, 3)
    _, out = wire.decode(frame_with({"dtype": "int16", "shape": [2, 3], "offset": 0, "nbytes": 12},
                                    a.tobytes()))
    np.testing.assert_array_equal(out["x"], a)
    _, out = wire.decode(frame_with({"dtype": "float32", "shape": [0, 2**40], "offset": 0, "nbytes": 0}))
    assert out["x"].shape == (0, 2**40)


class _Session:
    def __init__(self):
        self.p = HoverPolicy()

    def reset(self, new_task=False):
        pass

    def infer(self, image, instruction, proprio=None):
        return self.p.infer(image, instruction, proprio)


def test_port_zero_prints_the_bound_port(monkeypatch, capsys):
    import evla_jax.export_runtime as rt

    fake = types.SimpleNamespace(input_size=32, action_mode="absolute", chunk_len=8, ensembler="mad",
                                 manifest={"model": {"name": "fake"}}, session=_Session)
    monkeypatch.setattr(rt.ExportedPolicy, "load", staticmethod(lambda path: fake))
    started = []
    real_start = serve_policy.PolicyServer.start
    monkeypatch.setattr(serve_policy.PolicyServer, "start",
                        lambda self: started.append(self) or real_start(self))
    rc = []
    t = threading.Thread(target=lambda: rc.append(serve_policy.main(
        ["--policy", "fake", "--port", "0", "--token", TOKEN])), daemon=True)
    t.start()
    try:
        for _ in range(200):
            if started and started[0]._thread is not None:
                break
            time.sleep(0.02)
        out = ""
        for _ in range(200):
            out += capsys.readouterr().out
            if "ws://" in out:
                break
            time.sleep(0.02)
        port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", out).group(1))
        assert port != 0 and port == started[0].port
        remote = serve_policy.RemotePolicy(f"ws://127.0.0.1:{port}", token=TOKEN)
        try:
            assert remote.chunk_len == 8  # the printed port is where the server really listens
        finally:
            remote.close()
    finally:
        if started:
            started[0].stop()
        t.join(timeout=5)
    assert rc == [0]
