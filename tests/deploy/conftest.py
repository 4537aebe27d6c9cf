"""Helpers for the deploy tests: the firmware's C protocol core (built for the host by
firmware/build.py, loaded through tests/firmware's ctypes mirror) answering on the far end of a
pseudo-terminal, and small stand-ins for a camera and a policy."""

from __future__ import annotations

import os
import select
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
for p in (ROOT, ROOT / "firmware"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))


class PtyCore:
    """The C core behind a pty: a thread feeds it what the host writes and writes back what it
    answers, calling evla_update with a wall-clock millisecond counter like the sketch's loop.
    `mute` stops all answers (a dead link); `close()` makes the device vanish."""

    def __init__(self, make_core):
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self.t0 = time.monotonic()
        self.core = make_core(self.now())
        self.mute = False
        self.lock = threading.Lock()
        self.received = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def now(self) -> int:
        return int((time.monotonic() - self.t0) * 1000)

    def _run(self):
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self.master], [], [], 0.002)
                data = os.read(self.master, 4096) if r else b""
            except OSError:
                return
            with self.lock:
                if self.mute:
                    continue
                out = self.core.feed(data, self.now()) if data else b""
                self.received += len(data)
                self.core.update(self.now())
                out += self.core.take_tx()
            if out:
                try:
                    os.write(self.master, out)
                except OSError:
                    return

    def targets(self):
        with self.lock:
            return list(self.core.targets)

    def mode(self):
        with self.lock:
            self.core.update(self.now())
            return self.core.mode()

    def close(self):
        self._stop.set()
        self._thread.join(timeout=1)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture(scope="session")
def core_lib():
    import shutil

    from tests.firmware.conftest import FIRMWARE_ENV, _load
    from tests.require import require

    require(shutil.which("gcc"), "host gcc is missing: apt-get install gcc", env=FIRMWARE_ENV)
    import build as fw_build  # firmware/build.py

    return _load(fw_build.build_host_core())


@pytest.fixture
def pty_core(core_lib):
    from tests.firmware.conftest import Core

    pc = PtyCore(lambda now: Core(core_lib, now))
    yield pc
    pc.close()


class FakeCamera:
    """Fresh frames for `fresh` reads, then stale ones (the phone froze)."""

    name = "fake camera"

    def __init__(self, fresh: int = 10**9, size: int = 48):
        self.fresh, self.reads = fresh, 0
        self.frame = np.full((size, size + 16, 3), 128, np.uint8)

    def start(self):
        return self

    def stop(self):
        pass

    def read(self, max_age_s=0.3, wait_s=0.0):
        from deploy.camera import StaleFrameError

        self.reads += 1
        if self.reads > self.fresh:
            raise StaleFrameError(f"fake camera: newest frame is {self.reads - self.fresh} reads old")
        return self.frame, 0.0


class HoverPolicy:
    """Absolute poses circling slowly around the home pose; a chunk of 8, horizon 4."""

    action_mode, input_size, chunk_len, name = "absolute", 32, 8, "hover"

    def __init__(self):
        self.calls = 0
        self.instructions = []

    def reset(self, new_task=False):
        pass

    def infer(self, image, instruction, proprio=None):
        from evla_jax.export_runtime import PolicyStep

        assert image.shape == (32, 32, 3) and image.dtype == np.uint8
        self.instructions.append(instruction)
        k = np.arange(8) + 8 * self.calls
        self.calls += 1
        a = np.zeros((8, 7), np.float32)
        a[:, 0] = 0.20 + 0.03 * np.sin(k / 6)
        a[:, 1] = 0.03 * np.cos(k / 6)
        a[:, 2] = 0.15
        a[:, 6] = (k % 16) < 8
        return PolicyStep(actions=a, horizon=4, mad=np.zeros(8, np.float32), cont=a, disc=a,
                          confidence=np.ones_like(a), timing={"total_ms": 1.0})

    def close(self):
        pass
