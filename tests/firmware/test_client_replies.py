"""deploy.protocol.ArmLink against a scripted arm that answers every request with chosen bytes:
the malformed replies of issue 19 (good CRC but an unknown status byte, ack payloads too short
for the message) raise ArmLinkError naming the problem, and a fuzz test shows that random and
mutated replies (bad bytes, good CRC over wrong contents, truncated and padded payloads) never
raise anything but ArmLinkError from any request.  Virtual clock: no test sleeps."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deploy import protocol as hp


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class ScriptedPort:
    """pyserial-like port: each request frame written is answered by `reply(frame)` (bytes put on
    the line as they are); a lone 0x00 (the client's flush before a retry) gets no answer."""

    def __init__(self, clock, reply):
        self.clock, self.reply, self.rx, self.requests = clock, reply, bytearray(), []

    @property
    def in_waiting(self):
        return len(self.rx)

    def write(self, data):
        if data != b"\x00":
            frame = hp.decode_frame(bytes(data[:-1]))
            self.requests.append(frame)
            self.rx += self.reply(frame)
        return len(data)

    def read(self, size=1):
        self.clock.t += 0.001
        out = bytes(self.rx[:size])
        del self.rx[:size]
        return out


def link_answering(reply, **kw):
    clock = Clock()
    port = ScriptedPort(clock, reply)
    return hp.ArmLink(port, timeout=0.01, retries=kw.pop("retries", 1), clock=clock, **kw), port


def fixed(hexbytes):
    return lambda frame: bytes.fromhex(hexbytes)


def test_the_issue_frames_decode_as_described():
    """Independent check of the frames below: they carry a good CRC and seq 1 (the first request)."""
    assert hp.decode_frame(bytes.fromhex("0481010903e4a2")) == hp.Frame(0x81, 1, b"\x09\x00")
    assert hp.decode_frame(bytes.fromhex("0382010397aa")) == hp.Frame(0x82, 1, b"\x00")
    assert hp.decode_frame(bytes.fromhex("03810103c7f3")) == hp.Frame(0x81, 1, b"\x00")


def test_an_unknown_status_byte_with_a_good_crc_is_an_arm_link_error():
    link, _ = link_answering(fixed("0481010903e4a200"))
    with pytest.raises(hp.ArmLinkError, match="unknown status byte 0x09"):
        link.set_targets([1500] * 7)


@pytest.mark.parametrize("call,reply,match", [
    (lambda l: l.ping(), "0382010397aa00", "PING ack seq 1 carries 0 bytes after the status, expected 7"),
    (lambda l: l.set_targets([1500] * 7), "03810103c7f300", "SET_TARGETS ack seq 1 carries 0 bytes"),
])
def test_a_short_ack_payload_is_an_arm_link_error(call, reply, match):
    link, _ = link_answering(fixed(reply))
    with pytest.raises(hp.ArmLinkError, match=match):
        call(link)


def test_a_status_reply_with_an_unknown_mode_is_an_arm_link_error():
    data = bytes([7]) + bytes(33)  # mode 7 does not exist
    link, _ = link_answering(lambda f: hp.encode_frame(0x84, f.seq, b"\x00" + data))
    with pytest.raises(hp.ArmLinkError, match="mode 7"):
        link.status()


def test_well_formed_replies_still_parse():
    """The checks reject only what is malformed: a full ack of each kind gives the parsed value."""
    def reply(f):
        data = {hp.Msg.PING: bytes([1, 7, 20]) + struct.pack("<HH", 200, 2000),
                hp.Msg.SET_TARGETS: b"\x05", hp.Msg.SET_LIMITS: b"\x00", hp.Msg.RELAX: b"",
                hp.Msg.SET_OSC: b"\x79"}[f.type]
        return hp.encode_frame(0x80 | f.type, f.seq, b"\x04" + data)  # CLAMPED is a success

    link, _ = link_answering(reply)
    assert link.ping() == hp.PingInfo(1, 7, 20, 200, 2000)
    assert link.set_targets([1500] * 7) == 5
    assert link.set_limits([hp.ChannelLimit(500, 2500, 10)] * 7) == 0
    assert link.set_oscillator(25_000_000) == 0x79
    link.relax()


# -- fuzz ----------------------------------------------------------------------------------
REQUESTS = {
    "ping": lambda l: l.ping(),
    "set_targets": lambda l: l.set_targets([1500] * 7),
    "set_limits": lambda l: l.set_limits([hp.ChannelLimit(500, 2500, 10)] * 7),
    "relax": lambda l: l.relax(),
    "status": lambda l: l.status(),
    "set_oscillator": lambda l: l.set_oscillator(25_000_000),
    "connect": lambda l: l.connect(boot_timeout=0.005),
}
GOOD_DATA = {hp.Msg.PING: bytes([1, 7, 20]) + struct.pack("<HH", 200, 2000),
             hp.Msg.SET_TARGETS: b"\x00", hp.Msg.SET_LIMITS: b"\x00", hp.Msg.RELAX: b"",
             hp.Msg.STATUS: bytes([1, 0x7F, 1]) + bytes(31), hp.Msg.SET_OSC: b"\x79"}

mutation = st.one_of(
    st.tuples(st.just("raw"), st.binary(max_size=80)),  # line noise, delimiters included
    st.tuples(st.just("payload"), st.binary(max_size=40)),  # good CRC, right type/seq, any payload
    st.tuples(st.just("truncate"), st.integers(0, 40)),  # a good ack cut short (CRC recomputed)
    st.tuples(st.just("flip"), st.tuples(st.integers(0, 60), st.integers(0, 7))),  # one bit, CRC kept
    st.tuples(st.just("header"), st.tuples(st.integers(0, 255), st.integers(0, 255),
                                           st.binary(max_size=40))),  # any type/seq, good CRC
)


def mutated_reply(kind, arg, frame):
    good = b"\x00" + GOOD_DATA.get(frame.type, b"")
    if kind == "raw":
        return arg
    if kind == "payload":
        return hp.encode_frame(0x80 | frame.type, frame.seq, arg)
    if kind == "truncate":
        return hp.encode_frame(0x80 | frame.type, frame.seq, good[:arg])
    if kind == "flip":
        enc = bytearray(hp.encode_frame(0x80 | frame.type, frame.seq, good))
        i, bit = arg
        enc[i % len(enc)] ^= 1 << bit
        return bytes(enc)
    type_, seq, payload = arg
    return hp.encode_frame(type_, seq, payload)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(request=st.sampled_from(sorted(REQUESTS)), replies=st.lists(mutation, min_size=1, max_size=4))
def test_arm_link_raises_nothing_but_arm_link_error_on_any_reply(request, replies):
    """Each try of the request is answered by the next mutated reply (the last one repeats)."""
    answers = iter(replies)
    last = [replies[0]]

    def reply(frame):
        last[0] = next(answers, last[0])
        return mutated_reply(*last[0], frame)

    link, _ = link_answering(reply, retries=2)
    try:
        REQUESTS[request](link)
    except hp.ArmLinkError as e:
        assert str(e)  # every error says what was wrong
