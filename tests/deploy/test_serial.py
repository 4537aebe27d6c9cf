"""--robot=serial against the firmware: SerialArm over a real pseudo-terminal to the firmware's
C protocol core (the same protocol.c the Uno runs, built for the host), and to the whole sketch
in simavr (the simulated Uno, with its reset-on-open boot). Checks the handshake and calibrated
limits, pulses reaching the core, the control loop end to end with a relax at the end, keep-alives
while a slow policy thinks, and that a lost link (silence, or the device vanishing) is detected
and reported instead of hanging."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from deploy.arm import ArmCommand, LinkLost, SerialArm
from deploy.calibration import default_calibration
from deploy.controller import ControlLoop, LoopConfig
from deploy.ik import IKSolver

from .conftest import FakeCamera, HoverPolicy

RELAXED = 0


def make_arm(path, **kw):
    return SerialArm(path, default_calibration(), timeout=0.05, retries=2, boot_timeout=0.2, **kw)


def test_connect_sets_calibrated_limits_and_goes_home(pty_core):
    cal = default_calibration()
    arm = make_arm(pty_core.path)
    try:
        sent = arm.connect()
        s = pty_core.core.s
        for ch, (lo, hi, slew) in enumerate(cal.limits()):
            assert (s.min_us[ch], s.max_us[ch], s.slew_us[ch]) == (lo, hi, slew)
        assert pty_core.targets() == cal.to_pulses(sent.joints, 1.0)[0].tolist() == sent.pulses.tolist()
        assert pty_core.mode() != RELAXED
    finally:
        arm.disconnect()
    time.sleep(0.05)
    assert pty_core.mode() == RELAXED  # disconnect relaxes the servos


def test_send_action_reaches_the_core_after_every_clamp(pty_core):
    arm = make_arm(pty_core.path)
    arm.connect()
    try:
        q0 = arm.last.joints
        sent = arm.send_action(ArmCommand(q0 + np.array([0.02, 0.5, 0, 0, 0, 0]), 0.0))
        assert sent.clamped.joint_step == (1,)
        assert pty_core.targets() == sent.pulses.tolist()
        assert sent.pulses[6] == default_calibration().gripper.closed_us
        np.testing.assert_allclose(sent.joints, default_calibration().from_pulses(sent.pulses)[0])
    finally:
        arm.disconnect()


def test_control_loop_runs_over_the_serial_link(pty_core):
    arm = make_arm(pty_core.path)
    arm.connect()
    policy = HoverPolicy()
    seen = []
    try:
        report = ControlLoop(arm, FakeCamera(), policy, IKSolver(backend="jax"), "hover over the board",
                             LoopConfig(hz=50.0, realtime=True, max_steps=24, print_every=0),
                             on_step=lambda s: seen.append(pty_core.targets() == s["sent"].pulses.tolist())).run()
    finally:
        arm.disconnect()
    assert report.reason == "max_steps" and report.steps == 24 and report.ik_rejections == 0
    assert policy.calls == 6  # horizon 4 of each 8-step chunk
    assert all(seen)  # every step's pulses were acknowledged by the core before the next
    assert pty_core.core.s.rx_frames >= 24 and pty_core.core.s.crc_errors == 0
    assert report.timings["send"]["mean"] > 0


def test_silence_on_the_link_is_detected(pty_core):
    arm = make_arm(pty_core.path)
    arm.connect()
    pty_core.mute = True
    t0 = time.monotonic()
    report = ControlLoop(arm, FakeCamera(), HoverPolicy(), IKSolver(backend="jax"), "hover",
                         LoopConfig(hz=50.0, max_steps=50, print_every=0)).run()
    assert report.reason.startswith("serial link lost") and "no acknowledgement" in report.reason
    assert report.steps == 0 and time.monotonic() - t0 < 2.0  # 3 tries x 50 ms, not a hang
    assert not arm.connected
    arm.disconnect()


def test_a_vanished_device_is_detected(pty_core):
    arm = make_arm(pty_core.path)
    arm.connect()
    arm.send_action(ArmCommand(arm.last.joints, 1.0))
    pty_core.close()  # the USB cable is pulled
    with pytest.raises(LinkLost, match="serial"):
        for _ in range(3):
            arm.send_action(ArmCommand(arm.last.joints, 1.0))
    arm.disconnect()


def test_a_missing_port_is_reported():
    with pytest.raises(LinkLost, match="open"):
        make_arm("/dev/does-not-exist-evla").connect()


# --------------------------------------------------------------------------- the sketch in simavr


def test_serial_arm_drives_the_simulated_uno():
    import build as fw_build

    from tests.firmware.conftest import FIRMWARE_ENV
    from tests.require import require

    missing = fw_build.missing_tools() + fw_build.missing_sim()
    require(not missing, f"AVR toolchain / simavr missing ({', '.join(missing)}): "
            f"apt-get install {fw_build.APT_PACKAGES}", env=FIRMWARE_ENV)
    elf, harness = fw_build.build_sketch().elf, fw_build.build_harness()
    proc = subprocess.Popen([str(harness), str(elf), "60"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)
    try:
        line = proc.stdout.readline()
        while line and not line.startswith("PTY"):
            line = proc.stdout.readline()
        assert line.startswith("PTY"), "the simavr harness printed no PTY line"
        arm = SerialArm(line.split()[1], default_calibration(), timeout=0.2, retries=3, boot_timeout=5.0)
        arm.connect()
        assert arm.link.boots == 1  # the Uno's reset-on-open boot handshake
        report = ControlLoop(arm, FakeCamera(), HoverPolicy(), IKSolver(backend="jax"), "hover",
                             LoopConfig(hz=10.0, max_steps=10, print_every=0)).run()
        assert report.reason == "max_steps" and report.steps == 10
        st = arm.status()
        assert st.mode == 1 and st.crc_errors == 0
        assert list(st.outputs_us[:6]) != [0] * 6
        arm.disconnect()
    finally:
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_a_slow_policy_never_lets_the_firmware_watchdog_fire(pty_core):
    import threading

    HOLDING = 2

    class SlowPolicy(HoverPolicy):  # a 7B model on a CPU: far beyond the firmware's 200 ms hold
        def infer(self, *a, **kw):
            time.sleep(0.6)
            return super().infer(*a, **kw)

    arm = make_arm(pty_core.path)
    arm.connect()
    modes, done = [], threading.Event()

    def watch():
        while not done.is_set():
            modes.append(pty_core.mode())
            time.sleep(0.01)

    w = threading.Thread(target=watch)
    w.start()
    try:
        report = ControlLoop(arm, FakeCamera(), SlowPolicy(), IKSolver(backend="jax"), "hover",
                             LoopConfig(hz=20.0, max_steps=8, print_every=0)).run()
    finally:
        done.set()
        w.join()
        arm.disconnect()
    assert report.steps == 8 and report.policy_calls == 2
    assert report.holds >= 8  # ~5 keep-alives per 0.6 s inference
    assert HOLDING not in modes and RELAXED not in modes
