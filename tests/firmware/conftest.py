"""Fixtures for the firmware tests: the C core built for the host and driven through ctypes, the
Uno sketch built with avr-gcc, and the simavr harness.  Each fixture builds what it needs
(firmware/build.py caches by content) and skips with the missing package named when a
toolchain is absent (fails instead under CI=true or EVLA_REQUIRE_FIRMWARE_TOOLS=1: tests/require.py)."""

from __future__ import annotations

import ctypes
import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # deploy/, however pytest is started
    sys.path.insert(0, str(ROOT))

from tests.require import skip_or_fail  # noqa: E402

FIRMWARE_ENV = "EVLA_REQUIRE_FIRMWARE_TOOLS"  # =1: a missing toolchain fails even outside CI


def _load_build_module():
    """firmware/build.py under a unique name (a plain `import build` could find PyPA's build)."""
    spec = importlib.util.spec_from_file_location("evla_firmware_build", ROOT / "firmware" / "build.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


fw_build = sys.modules.get("evla_firmware_build") or _load_build_module()

N = 7
U8, U16, U32 = ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32


class CoreStruct(ctypes.Structure):
    """Mirror of struct evla_core (protocol.h); its size is checked against the C sizeof."""

    _fields_ = [("min_us", U16 * N), ("max_us", U16 * N), ("slew_us", U16 * N), ("target_us", U16 * N),
                ("output_us", U16 * N), ("last_us", U16 * N),
                ("osc_hz", U32), ("boot_ms", U32), ("last_valid_ms", U32), ("last_tick_ms", U32),
                ("prescale", U8), ("held", U8), ("dirty", U8), ("pca_reinit", U8), ("flags", U8),
                ("reset_cause", U8),
                ("rx_frames", U16), ("crc_errors", U16), ("dropped", U16), ("i2c_errors", U16),
                ("tx_overflows", U16),
                ("rx_len", U8), ("rx_overflow", U8), ("rx_buf", U8 * 64), ("tx_len", U8), ("tx_buf", U8 * 96)]


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    P, S = ctypes.POINTER(CoreStruct), ctypes.c_size_t
    sig = {
        "evla_crc16": (U16, [ctypes.c_char_p, S, U16]),
        "evla_cobs_encode": (S, [ctypes.c_char_p, S, ctypes.c_char_p]),
        "evla_cobs_decode": (ctypes.c_int, [ctypes.c_char_p, S, ctypes.c_char_p]),
        "evla_prescale_for": (U8, [U32]),
        "evla_us_to_counts": (U16, [U16, U32, U8]),
        "evla_init": (None, [P, U32]),
        "evla_feed": (None, [P, U8, U32]),
        "evla_update": (U8, [P, U32]),
        "evla_announce_boot": (None, [P]),
        "evla_take_tx": (S, [P, ctypes.c_char_p, S]),
        "evla_pca_frame": (None, [P, ctypes.c_char_p]),
        "evla_note_i2c": (None, [P, U8]),
        "evla_mode": (U8, [P, U32]),
        "evla_energized_mask": (U8, [P]),
        "evla_core_size": (S, []),
    }
    for name, (res, args) in sig.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    assert lib.evla_core_size() == ctypes.sizeof(CoreStruct), "CoreStruct is out of date with protocol.h"
    return lib


class Core:
    """One firmware core instance with a caller-driven millisecond clock."""

    def __init__(self, lib: ctypes.CDLL, now_ms: int = 0):
        self.lib, self.now = lib, now_ms
        self.s = CoreStruct()
        self.p = ctypes.byref(self.s)
        lib.evla_init(self.p, now_ms)

    def feed(self, data: bytes, now_ms: int | None = None) -> bytes:
        """Feed bytes at now_ms (default: the current clock); returns what the core sends back."""
        if now_ms is not None:
            self.now = now_ms
        for b in data:
            self.lib.evla_feed(self.p, b, self.now & 0xFFFFFFFF)
        return self.take_tx()

    def update(self, now_ms: int) -> bool:
        self.now = now_ms
        return bool(self.lib.evla_update(self.p, now_ms & 0xFFFFFFFF))

    def run(self, until_ms: int, step_ms: int = 1) -> int:
        """Call update every step_ms up to until_ms (as the sketch's loop does); returns writes."""
        writes = 0
        while self.now + step_ms <= until_ms:
            writes += self.update(self.now + step_ms)
        return writes

    def take_tx(self) -> bytes:
        buf = ctypes.create_string_buffer(256)
        n = self.lib.evla_take_tx(self.p, buf, 256)
        return buf.raw[:n]

    def pca_frame(self) -> bytes:
        buf = ctypes.create_string_buffer(29)
        self.lib.evla_pca_frame(self.p, buf)
        return buf.raw

    @property
    def outputs(self) -> list[int]:
        return list(self.s.output_us)

    @property
    def targets(self) -> list[int]:
        return list(self.s.target_us)

    def mode(self) -> int:
        return self.lib.evla_mode(self.p, self.now & 0xFFFFFFFF)


def _skip(reason: str):
    """Skip, or fail under CI=true or EVLA_REQUIRE_FIRMWARE_TOOLS=1 (both install the toolchain)."""
    skip_or_fail(reason, env=FIRMWARE_ENV)


@pytest.fixture(scope="session")
def core_lib() -> ctypes.CDLL:
    if fw_build.shutil.which("gcc") is None:
        _skip("host gcc is missing: apt-get install gcc")
    return _load(fw_build.build_host_core())


@pytest.fixture(scope="session")
def make_core(core_lib):
    """A factory (stateless, so one per session): make_core(now_ms) -> a fresh Core."""
    return lambda now_ms=0: Core(core_lib, now_ms)


@pytest.fixture(scope="session")
def sketch() -> "fw_build.SketchBuild":
    missing = fw_build.missing_tools()
    if missing:
        _skip(f"AVR toolchain missing ({', '.join(missing)}): apt-get install {fw_build.APT_PACKAGES}")
    return fw_build.build_sketch()


@pytest.fixture(scope="session")
def harness() -> Path:
    missing = fw_build.missing_sim()
    if missing:
        _skip(f"simavr missing ({', '.join(missing)}): apt-get install {fw_build.APT_PACKAGES}")
    return fw_build.build_harness()


@pytest.fixture(scope="session")
def arduino_builder() -> str:
    path = fw_build.shutil.which("arduino-builder")
    if path is None:
        _skip(f"arduino-builder missing: apt-get install {fw_build.APT_PACKAGES}")
    return path


@pytest.fixture(scope="session")
def firmware_build():
    """The firmware/build.py module."""
    return fw_build
