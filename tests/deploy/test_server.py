"""The policy server: the wire format (numpy without pickle, malformed frames refused), the
shared token, the loopback default, replies with the server's timing, one ensembler state per
connection, and run_arm's --policy=ws:// client."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from deploy import wire
from deploy.serve_policy import PolicyServer, RemotePolicy, is_loopback, main as serve_main

from .conftest import HoverPolicy

TOKEN = "test-token-0123456789"


def test_wire_round_trip_keeps_dtypes_and_shapes():
    arrays = {"image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
              "x": np.linspace(0, 1, 7, dtype=np.float32), "b": np.array([True, False]),
              "empty": np.zeros((0, 4), np.int32), "t": np.arange(6, dtype=np.float64).reshape(2, 3).T}
    meta, out = wire.decode(wire.encode({"type": "infer", "instruction": "é"}, arrays))
    assert meta == {"type": "infer", "instruction": "é"}
    for k, v in arrays.items():
        assert out[k].dtype == v.dtype and out[k].shape == v.shape
        np.testing.assert_array_equal(out[k], v)


def test_wire_refuses_objects_and_malformed_frames():
    with pytest.raises(wire.WireError, match="dtype"):
        wire.encode(arrays={"o": np.array([object()])})
    good = wire.encode({"a": 1}, {"x": np.zeros(4, np.float32)})
    n = struct.unpack("<I", good[4:8])[0]
    with pytest.raises(wire.WireError, match="magic"):
        wire.decode(b"PICK" + good[4:])
    with pytest.raises(wire.WireError, match="past"):
        wire.decode(good[:-1])  # truncated array bytes
    evil = good[:8 + n].replace(b'"float32"', b'"object"') + good[8 + n:]
    evil = evil[:4] + struct.pack("<I", n + len('"object"') - len('"float32"')) + evil[8:]
    with pytest.raises(wire.WireError, match="not allowed"):
        wire.decode(evil)
    with pytest.raises(wire.WireError, match="binary"):
        wire.decode("text")


class Counter:
    """A session whose answers count its own calls: per-connection state is visible. It records
    every reset it receives; a new task starts its chunks over."""

    def __init__(self):
        self.p, self.resets = HoverPolicy(), []

    def reset(self, new_task=False):
        self.resets.append(new_task)
        if new_task:
            self.p = HoverPolicy()

    def infer(self, image, instruction, proprio=None):
        if instruction == "explode":
            raise ValueError("boom")
        return self.p.infer(image, instruction, proprio)


@pytest.fixture
def sessions():
    """The server's sessions, one per connection, in the order the connections came."""
    return []


@pytest.fixture
def server(sessions):
    def make_session():
        sessions.append(Counter())
        return sessions[-1]

    s = PolicyServer(make_session, {"input_size": 32, "action_mode": "absolute", "chunk_len": 8, "name": "t"},
                     TOKEN, port=0).start()
    yield s
    s.stop()


def test_infer_over_websocket_with_server_timing(server, sessions):
    url = f"ws://127.0.0.1:{server.port}"
    a, b = RemotePolicy(url, token=TOKEN), RemotePolicy(url, token=TOKEN)
    try:
        assert (a.input_size, a.action_mode, a.chunk_len) == (32, "absolute", 8)
        img = np.zeros((32, 32, 3), np.uint8)
        first = a.infer(img, "hover", proprio=np.zeros(8))
        second = a.infer(img, "hover")
        other = b.infer(img, "hover")
        ref = HoverPolicy()
        np.testing.assert_array_equal(first.actions, ref.infer(img, "x").actions)
        np.testing.assert_array_equal(second.actions, ref.infer(img, "x").actions)
        np.testing.assert_array_equal(other.actions, first.actions)  # b has its own state
        assert first.horizon == 4 and first.actions.dtype == np.float32
        t = first.timing
        assert t["server"]["policy_ms"] >= 0 and 0 <= t["server_ms"] <= t["total_ms"]
        third = ref.infer(img, "x").actions  # what a would answer next without a new task
        assert len(sessions) == 2 and sessions[0].resets == sessions[1].resets == []
        a.reset()
        a.reset(new_task=True)  # reaches a's session only, with its flag; a starts its chunks over
        assert sessions[0].resets == [False, True] and sessions[1].resets == []
        np.testing.assert_array_equal(a.infer(img, "hover").actions, first.actions)
        np.testing.assert_array_equal(b.infer(img, "hover").actions, second.actions)  # b's 2nd call
        np.testing.assert_array_equal(a.infer(img, "hover").actions, second.actions)
        assert not np.array_equal(third, first.actions)  # so the check above can fail
        with pytest.raises(RuntimeError, match="boom"):
            a.infer(img, "explode")
        assert a.infer(img, "hover").horizon == 4  # the server keeps serving after an error
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("token", ["wrong-token-123", None])
def test_wrong_or_missing_token_is_refused(server, token, monkeypatch):
    monkeypatch.delenv("EVLA_POLICY_TOKEN", raising=False)
    url = f"ws://127.0.0.1:{server.port}"
    if token is None:
        with pytest.raises(ValueError, match="token"):
            RemotePolicy(url)
    else:
        with pytest.raises(ConnectionError, match="401|token"):
            RemotePolicy(url, token=token)


def test_loopback_by_default_and_no_generated_token_beyond_it(capsys):
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and not is_loopback("0.0.0.0")
    assert serve_main(["--policy", "unused", "--host", "0.0.0.0"]) == 2
    assert "refusing" in capsys.readouterr().out
    with pytest.raises(ValueError, match="token"):
        PolicyServer(Counter, {}, "short")
