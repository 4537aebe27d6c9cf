"""The whole sketch, built offline with avr-gcc and Debian's Arduino core, running in simavr
(firmware/sim/arm_sim.c) with a simulated PCA9685 on its I2C bus, driven by deploy.protocol's
ArmLink through a pseudo-terminal.  The harness resets the chip whenever the port is opened, as
an Uno does, so every test starts from a fresh boot while the PCA9685 keeps its registers.

Checks: the start sequence and outputs off at boot, targets reaching the PCA9685 registers as
the datasheet's counts under the slew limit, a corrupted frame refused, hold then relax on
silence (in simulated time, from the last frame delimiter the UART received), and a stuck I2C
bus that times out instead of hanging the loop.  Simulated time runs at wall-clock speed."""

from __future__ import annotations

import subprocess
import threading
import time
from dataclasses import dataclass
from fractions import Fraction

import pytest

from deploy import protocol as hp

WIDE = [hp.ChannelLimit(500, 2500, 20)] * 7
SLEEP = 0x10  # PCA9685 MODE1.SLEEP
POSE = [1000, 1250, 1500, 1750, 2000, 2300, 700]


def counts(us, osc=25_000_000, prescale=121):
    return int(Fraction(us * osc, (prescale + 1) * 1_000_000) + Fraction(1, 2))


@dataclass(frozen=True)
class Pca:
    t_us: int
    mode1: int
    mode2: int
    prescale: int
    regs: tuple[tuple[int, int], ...]  # (ON, OFF) 13-bit values with the FULL bits, 16 channels

    def pulse(self, ch: int) -> int | None:
        """Counts of the pulse on a channel, None when it is off (full-off bit)."""
        on, off = self.regs[ch]
        return None if off & 0x1000 else (off & 0xFFF) - (on & 0xFFF)

    def pulses(self) -> list[int | None]:
        return [self.pulse(ch) for ch in range(7)]


class ArmSim:
    def __init__(self, harness, elf, max_wall=100):
        self.proc = subprocess.Popen([str(harness), str(elf), str(max_wall)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: list[str] = []
        self.cond = threading.Condition()
        threading.Thread(target=self._reader, daemon=True).start()
        self.pty = self.wait_line("PTY", 20).split()[1]

    def _reader(self):
        for line in self.proc.stdout:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()

    def wait_line(self, prefix, timeout, start=0):
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for line in self.lines[start:]:
                    if line.startswith(prefix):
                        return line
                left = deadline - time.monotonic()
                assert left > 0 and self.proc.poll() is None, f"no {prefix!r}; got {self.lines[-20:]}"
                self.cond.wait(left)

    def mark(self) -> int:
        with self.cond:
            return len(self.lines)

    def since(self, mark: int, prefix: str) -> list[str]:
        with self.cond:
            return [l for l in self.lines[mark:] if l.startswith(prefix)]

    def pca(self, mark: int = 0) -> list[Pca]:
        out = []
        for line in self.since(mark, "PCA "):
            f = line.split()
            regs = tuple(tuple(int(x, 16) for x in r.split(":")) for r in f[5:21])
            out.append(Pca(int(f[1]), int(f[2], 16), int(f[3], 16), int(f[4], 16), regs))
        return out

    def command(self, text):
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def connect(self) -> hp.ArmLink:
        self.boot_mark = mark = self.mark()
        link = hp.ArmLink.open(self.pty, timeout=0.1, retries=3)
        self.wait_line("RESET", 5, mark)
        info = link.connect(boot_timeout=5.0)
        assert info.version == hp.PROTOCOL_VERSION and link.boots == 1
        return link

    def close(self):
        if self.proc.poll() is None:
            self.command("quit")
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def sim(sketch, harness):
    s = ArmSim(harness, sketch.elf)
    yield s
    s.close()
    crashes = [l for l in s.lines if l.startswith(("EXIT crashed", "WATCHDOG", "WARN"))]
    assert not crashes, crashes


@pytest.fixture
def link(sim):
    link = sim.connect()
    yield link
    link.close()
    time.sleep(0.02)  # let the harness see the port close, so the next open resets the chip


def until(done, keepalive=None, timeout=15.0, period=0.04):
    """Poll done() in wall time; simulated time may run slower than wall time on a loaded host."""
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, "condition not reached in simulated time"
        if keepalive:
            keepalive()
        time.sleep(period)


def settle(sim, link, pulses):
    """Send limits, then stream the targets until the PCA9685 shows them; returns that state."""
    link.set_limits(WIDE)
    mark, want = sim.mark(), [counts(us) for us in pulses]
    until(lambda: (log := sim.pca(mark)) and log[-1].pulses() == want, lambda: link.set_targets(pulses))
    return sim.pca(mark)[-1]


def test_boot_starts_the_pca_with_outputs_off(sim, link):
    log = sim.pca(sim.boot_mark)
    assert log, "no PCA9685 writes after boot"
    first, last = log[0], log[-1]
    assert first.mode1 & SLEEP and all(first.pulse(ch) is None for ch in range(16))
    assert (last.mode1, last.mode2, last.prescale) == (0x20, 0x04, 121)  # awake, auto-increment
    assert last.pulses() == [None] * 7
    assert link.status().mode == hp.Mode.RELAXED


def test_targets_reach_the_pca_registers_under_the_slew_limit(sim, link):
    start = [1500] * 7
    settle(sim, link, start)
    mark = sim.mark()
    final = settle(sim, link, POSE)
    assert all(final.pulse(ch) is None for ch in range(7, 16))  # channels 7..15 untouched
    ramp = [p.pulses() for p in sim.pca(mark)]
    step = counts(20) + 1  # 20 us a tick, plus rounding
    prev = [counts(us) for us in start]
    for pulses in ramp:
        assert all(abs(a - b) <= step for a, b in zip(pulses, prev)), (prev, pulses)
        prev = pulses
    times = [p.t_us for p in sim.pca(mark)]
    assert min(b - a for a, b in zip(times, times[1:])) >= 19_000  # at most one step per 20 ms tick
    assert len(ramp) >= (2300 - 1500) // 20  # the longest move needs 40 ticks


def test_a_corrupted_frame_is_refused(sim, link):
    before = settle(sim, link, POSE)
    seq = 77
    good = hp.encode_frame(hp.Msg.SET_TARGETS, seq, hp.pack_targets([2400] * 7))
    frame = bytearray(hp.cobs_decode(good[:-1]))
    frame[5] ^= 0x20  # payload bit flipped, CRC left as it was
    mark = sim.mark()
    link.port.write(b"\x00" + hp.cobs_encode(bytes(frame)) + b"\x00")
    decoder, deadline, replies = hp.FrameDecoder(), time.monotonic() + 1.0, []
    while not replies and time.monotonic() < deadline:
        replies = decoder.feed(link.port.read(64))
    assert replies == [hp.Frame(0x81, seq, bytes([hp.Status.CRC_ERROR]))]
    link.set_targets(POSE)  # a valid keep-alive, so only the corruption could move anything
    time.sleep(0.1)
    assert all(p.pulses() == before.pulses() for p in sim.pca(mark))
    assert link.status().crc_errors == 1


def test_silence_holds_then_relaxes(sim, link):
    settle(sim, link, [1500] * 7)
    mark = sim.mark()
    link.set_targets([2400] * 7)  # a long move, then nothing
    until(lambda: any(p.pulses() == [None] * 7 for p in sim.pca(mark)), period=0.1)
    last_rx = int(sim.since(mark, "RXD")[-1].split()[1])
    log = sim.pca(mark)
    off = [p for p in log if p.pulses() == [None] * 7]
    moving = [p for p in log if p.t_us < off[0].t_us]
    # 2 s after the last frame, to within millis()' 1.024 ms steps and one loop pass
    assert 1_998_000 <= off[0].t_us - last_rx <= 2_005_000, (off[0].t_us, last_rx)
    assert moving[-1].t_us - last_rx <= 200_000 + 20_000  # hold: no step after 200 ms + a tick
    assert moving[-1].pulse(0) < counts(2400)  # held short of the target
    assert link.status().mode == hp.Mode.RELAXED


def test_reopening_the_port_resets_the_arm_and_outputs_go_off(sim, link):
    settle(sim, link, POSE)
    link.close()
    time.sleep(0.02)
    mark = sim.mark()
    link2 = sim.connect()  # a fresh BOOT frame, handshake instead of a fixed sleep
    try:
        assert link2.status().mode == hp.Mode.RELAXED
        after = sim.pca(mark)  # the PCA9685 kept running the old pulses through the reset
        assert after and all(p.pulse(ch) is None for p in after for ch in range(16))
        assert after[0].mode1 == 0x20  # the first write after reset is all-off, even before sleep
    finally:
        link2.close()


def test_a_stuck_i2c_bus_times_out_instead_of_hanging(sim, link):
    settle(sim, link, POSE)
    sim.command("hang 1")
    mark = sim.mark()
    # every request is acknowledged while the bus is stuck: the loop never hangs
    until(lambda: link.status().i2c_errors >= 3, lambda: link.set_targets(POSE))
    st = link.status()
    assert st.flags & 0x02 and not st.flags & 0x01 and st.mode == hp.Mode.ACTIVE
    assert sim.since(mark, "HANG")
    sim.command("hang 0")
    mark = sim.mark()
    until(lambda: link.status().flags & 0x01, lambda: link.set_targets(POSE))
    link.set_targets(POSE)
    until(lambda: (log := sim.pca(mark)) and log[-1].pulses() == [counts(us) for us in POSE])
    log = sim.pca(mark)
    assert any(p.mode1 & SLEEP for p in log), "no PCA9685 restart after the bus recovered"
    assert log[-1].mode1 == 0x20
    sim.command("nack 1")  # a chip that stops answering its address: NACK, counted, retried
    until(lambda: link.status().i2c_errors > st.i2c_errors + 2, lambda: link.set_targets(POSE))
    sim.command("nack 0")
    assert sim.since(mark, "NACK")


def test_watchdog_armed_and_ram_fits_the_uno(sim, sketch):
    mark = sim.mark()
    sim.command("stat")
    fields = sim.wait_line("STAT", 5, mark).split()
    peak_stack, wdtcsr = int(fields[5]), int(fields[6], 16)
    assert wdtcsr & 0x08 and (wdtcsr & 0x07) | ((wdtcsr >> 2) & 0x08) == 4  # WDE, 250 ms (WDP = 4)
    assert 0 < peak_stack and sketch.ram_bytes + peak_stack <= 2048 - 256  # keep 256 B spare


def test_only_well_formed_frames_of_known_types_keep_the_arm_alive(sim, link):
    """Good-CRC frames the arm cannot use (unknown type, wrong length) keep coming every 50 ms
    after the last SET_TARGETS; they are answered but are no sign of life: hold at 200 ms and
    relax at 2 s after that SET_TARGETS, as in silence."""
    settle(sim, link, [1500] * 7)
    mark = sim.mark()
    link.set_targets([2400] * 7)  # the last well-formed frame: its delimiter is the first RXD below
    junk = [hp.encode_frame(0x33, 1), hp.encode_frame(hp.Msg.SET_TARGETS, 2, bytes(13)),
            hp.encode_frame(hp.Msg.PING, 3, b"\x00"), hp.encode_frame(hp.Msg.STATUS, 4, b"\x01\x02")]
    decoder, replies, k = hp.FrameDecoder(), [], 0
    deadline = time.monotonic() + 20
    while not any(p.pulses() == [None] * 7 for p in sim.pca(mark)):
        rx = sim.since(mark, "RXD")
        log = sim.pca(mark)
        assert time.monotonic() < deadline and not (rx and log and log[-1].t_us - int(rx[0].split()[1])
                                                     > 3_000_000), "no relax: the junk fed the watchdog"
        link.port.write(junk[k % len(junk)])
        k += 1
        replies += decoder.feed(link.port.read(256))
        time.sleep(0.05)
    last_valid = int(sim.since(mark, "RXD")[0].split()[1])
    log = sim.pca(mark)
    off = [p for p in log if p.pulses() == [None] * 7]
    moving = [p for p in log if p.t_us < off[0].t_us]
    assert k >= 20 and {r.payload[0] for r in replies} <= {hp.Status.UNKNOWN_TYPE, hp.Status.BAD_LENGTH}
    assert replies, "the arm did not answer the junk"
    assert 1_998_000 <= off[0].t_us - last_valid <= 2_005_000, (off[0].t_us, last_valid)
    steps = [p for a, p in zip(moving, moving[1:]) if p.pulses() != a.pulses()]
    assert steps[-1].t_us - last_valid <= 200_000 + 20_000  # held: no step after 200 ms + a tick


def test_narrowed_limits_are_reached_under_the_slew_limit(sim, link):
    """2400 us, then SET_LIMITS max 1200: the PCA9685 registers ramp down 20 us a tick (60 ticks)
    instead of jumping 1200 us in one."""
    start = settle(sim, link, [2400] * 7)
    mark = sim.mark()
    narrow = [hp.ChannelLimit(500, 1200, 20)] * 7
    assert link.set_limits(narrow) == 0b1111111  # every target clamped into the new range
    want = [counts(1200)] * 7
    until(lambda: (log := sim.pca(mark)) and log[-1].pulses() == want, lambda: link.set_targets([2400] * 7))
    ramp = [p.pulses() for p in sim.pca(mark)]
    step = counts(20) + 1
    prev = start.pulses()
    for pulses in ramp:
        assert all(abs(a - b) <= step for a, b in zip(pulses, prev)), (prev, pulses)
        prev = pulses
    assert len({tuple(p) for p in ramp}) >= (2400 - 1200) // 20
