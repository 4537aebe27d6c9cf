"""Framing: the C core's CRC and COBS against independent references (binascii.crc_hqx, the
`cobs` package when installed, deploy.protocol's Python code), and frames built on one side
decoded on the other."""

import binascii
import ctypes
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deploy import protocol as hp
from tests.require import require_modules


def c_crc(lib, data: bytes) -> int:
    return lib.evla_crc16(data, len(data), 0xFFFF)


def c_encode(lib, data: bytes) -> bytes:
    out = ctypes.create_string_buffer(len(data) + len(data) // 254 + 2)
    n = lib.evla_cobs_encode(data, len(data), out)
    return out.raw[:n]


def c_decode(lib, data: bytes):
    out = ctypes.create_string_buffer(max(len(data), 1))
    n = lib.evla_cobs_decode(data, len(data), out)
    return None if n < 0 else out.raw[:n]


def test_crc_check_value(core_lib):
    # The catalogued check value of CRC-16/CCITT-FALSE over "123456789" is 0x29B1.
    assert c_crc(core_lib, b"123456789") == 0x29B1 == binascii.crc_hqx(b"123456789", 0xFFFF)
    assert c_crc(core_lib, b"") == 0xFFFF


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_crc_matches_binascii(core_lib, data):
    assert c_crc(core_lib, data) == binascii.crc_hqx(data, 0xFFFF) == hp.crc16(data)


def cobs_reference():
    (cobs,) = require_modules("cobs.cobs", hint="pip install -e '.[test]' (cobs: the independent COBS reference)")
    return cobs


try:
    from cobs import cobs as COBS_PACKAGE
except ImportError:  # the C and Python codecs are still checked against each other
    COBS_PACKAGE = None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600) | st.lists(st.sampled_from([0, 1, 255]), max_size=600).map(bytes))
def test_cobs_matches_independent_implementations(core_lib, data):
    enc = c_encode(core_lib, data)
    assert enc == hp.cobs_encode(data) and 0 not in enc
    assert c_decode(core_lib, enc) == data == hp.cobs_decode(enc)
    if COBS_PACKAGE is not None:
        assert enc == COBS_PACKAGE.encode(data)


@pytest.mark.parametrize("n", [253, 254, 255, 508, 509])
def test_cobs_block_boundaries(core_lib, n):
    ref = cobs_reference()
    data = bytes((i % 255) + 1 for i in range(n))  # no zeros: full 254-byte blocks
    assert c_encode(core_lib, data) == ref.encode(data)
    assert c_decode(core_lib, ref.encode(data)) == data


@pytest.mark.parametrize("bad", [b"\x05\x01\x02", b"\x00", b"\x03\x01\x00\x02", b"\x02\x01\x09"])
def test_cobs_decode_rejects_malformed(core_lib, bad):
    assert c_decode(core_lib, bad) is None
    with pytest.raises(hp.FrameError):
        hp.cobs_decode(bad)


def test_cobs_decode_in_place(core_lib):
    data = bytes(range(0, 50)) * 2
    enc = c_encode(core_lib, data)
    buf = ctypes.create_string_buffer(enc, len(enc))
    n = core_lib.evla_cobs_decode(buf, len(enc), buf)
    assert buf.raw[:n] == data


def test_host_frame_layout_is_the_issue_s():
    frame = hp.encode_frame(0x01, 7, struct.pack("<7H", *range(1000, 1007)))
    assert frame.endswith(b"\x00") and 0 not in frame[:-1]
    raw = hp.cobs_decode(frame[:-1])
    assert raw[:2] == b"\x01\x07"
    assert struct.unpack("<H", raw[-2:])[0] == binascii.crc_hqx(raw[:-2], 0xFFFF)
    assert hp.decode_frame(frame[:-1]) == hp.Frame(1, 7, raw[2:-2])


def test_host_decode_rejects_crc_and_runts():
    good = hp.encode_frame(2, 1)[:-1]
    raw = bytearray(hp.cobs_decode(good))
    raw[0] ^= 0x04
    with pytest.raises(hp.FrameError, match="CRC"):
        hp.decode_frame(hp.cobs_encode(bytes(raw)))
    with pytest.raises(hp.FrameError, match="shorter"):
        hp.decode_frame(hp.cobs_encode(b"\x02\x01\x00"))


def test_host_stream_decoder_resynchronises():
    dec = hp.FrameDecoder(max_len=64)
    stream = b"\x13\x37garbage\x00" + hp.encode_frame(0x82, 5, b"\x00") + b"\xff" * 100 + b"\x00"
    stream += hp.encode_frame(0x84, 6, b"\x00abc")
    frames = dec.feed(stream[:10]) + dec.feed(stream[10:])
    assert frames == [hp.Frame(0x82, 5, b"\x00"), hp.Frame(0x84, 6, b"\x00abc")]
    assert dec.errors == 2


def test_core_reply_decodes_with_host_code(make_core):
    core = make_core()
    reply = core.feed(hp.encode_frame(hp.Msg.PING, 42))
    frames = hp.FrameDecoder().feed(reply)
    assert [(f.type, f.seq) for f in frames] == [(0x82, 42)]
