"""The policy server's message format: a JSON header plus raw array bytes, never pickle.

    frame = b"EVLA" | u32 little-endian header length | header JSON (UTF-8) | array bytes
    header = {"meta": {...JSON values...},
              "arrays": {name: {"dtype": "float32", "shape": [8, 7], "offset": 0, "nbytes": 224}}}

Only plain numeric and bool dtypes are accepted (no object arrays, so decoding a message runs no
code); sizes and offsets are checked against the frame before any array is built.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np

MAGIC = b"EVLA"
DTYPES = ("bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float16",
          "float32", "float64")
MAX_BYTES = 64 << 20


class WireError(ValueError):
    pass


def encode(meta: dict | None = None, arrays: dict | None = None) -> bytes:
    header, chunks, offset = {"meta": meta or {}, "arrays": {}}, [], 0
    for name, a in (arrays or {}).items():
        a = np.ascontiguousarray(a)
        if a.dtype.name not in DTYPES:
            raise WireError(f"array {name!r} has dtype {a.dtype}; send one of {DTYPES}")
        header["arrays"][name] = {"dtype": a.dtype.name, "shape": list(a.shape), "offset": offset,
                                  "nbytes": a.nbytes}
        chunks.append(a.tobytes())
        offset += a.nbytes
    h = json.dumps(header, separators=(",", ":")).encode("utf-8")
    return MAGIC + struct.pack("<I", len(h)) + h + b"".join(chunks)


def decode(frame: bytes) -> tuple[dict, dict]:
    """-> (meta, arrays). Raises WireError on anything malformed."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary frame, got {type(frame).__name__}")
    frame = bytes(frame)
    if len(frame) > MAX_BYTES:
        raise WireError(f"frame of {len(frame)} bytes exceeds {MAX_BYTES}")
    if len(frame) < 8 or frame[:4] != MAGIC:
        raise WireError("not an EVLA frame (bad magic)")
    (n,) = struct.unpack("<I", frame[4:8])
    if 8 + n > len(frame):
        raise WireError("header length runs past the frame")
    try:
        header = json.loads(frame[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise WireError(f"bad header: {e}") from None
    if not isinstance(header, dict) or not isinstance(header.get("arrays", {}), dict):
        raise WireError("header must be an object with 'meta' and 'arrays'")
    body = memoryview(frame)[8 + n:]
    arrays = {}
    for name, spec in header.get("arrays", {}).items():
        try:
            dtype, shape = spec["dtype"], tuple(int(s) for s in spec["shape"])
            off, nbytes = int(spec["offset"]), int(spec["nbytes"])
        except (KeyError, TypeError, ValueError):
            raise WireError(f"array {name!r}: bad spec {spec}") from None
        if dtype not in DTYPES:
            raise WireError(f"array {name!r}: dtype {dtype!r} not allowed")
        # Python integers: a product in int64 can wrap ([2**32, 2**32] -> 0) and pass the check.
        if any(s < 0 for s in shape) or math.prod(shape) * np.dtype(dtype).itemsize != nbytes:
            raise WireError(f"array {name!r}: shape {shape} and nbytes {nbytes} disagree")
        if off < 0 or off + nbytes > len(body):
            raise WireError(f"array {name!r}: bytes {off}..{off + nbytes} run past the frame")
        arrays[name] = np.frombuffer(body[off:off + nbytes], dtype=dtype).reshape(shape).copy()
    meta = header.get("meta", {})
    if not isinstance(meta, dict):
        raise WireError("meta must be an object")
    return meta, arrays
