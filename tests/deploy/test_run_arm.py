"""`python deploy/run_arm.py`: with no arguments it runs the simulated arm for a bounded episode
and reports success; with --robot=serial it drives the firmware's protocol core behind a pty,
with a DroidCam-style MJPEG camera and a policy served over ws://; a camera that dies stops and
relaxes the arm, and so do a signal and a stop request."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from deploy.arm import DryRunArm
from deploy.controller import ControlLoop, LoopConfig
from deploy.ik import IKSolver
from deploy.serve_policy import PolicyServer

from .conftest import FakeCamera, HoverPolicy
from .test_camera import Stream

TOKEN = "run-arm-test-token"
RELAXED = 0


def test_no_arguments_runs_the_simulated_arm_and_reports_success(capsys, monkeypatch):
    from deploy import run_arm

    monkeypatch.delenv("EVLA_POLICY", raising=False)
    assert run_arm.main([]) == 0
    out = capsys.readouterr().out
    assert "robot: sim real/pick_ball_away" in out and "camera: sim" in out
    assert "ended by success" in out and "success: True" in out
    assert " Hz" in out and "step   10" in out  # rate and timing printed live
    # unpaced without --realtime, and the rate reported is the one measured over the episode
    assert "rate: unpaced, as fast as the simulator goes (--realtime holds 10 Hz)" in out
    achieved = float(out.split("rate achieved: ")[1].split(" Hz")[0])
    summary_hz = float(out.split("ended by success")[1].split(" Hz;")[0].rsplit(" ", 1)[-1])
    assert achieved == pytest.approx(summary_hz, abs=0.051) and achieved > 0


def test_a_stale_camera_holds_then_stops_the_arm():
    arm = DryRunArm()
    arm.connect()
    seen = []
    report = ControlLoop(arm, FakeCamera(fresh=6), HoverPolicy(), IKSolver(backend="jax"), "hover",
                         LoopConfig(hz=50.0, realtime=True, max_steps=200, camera_grace_s=0.2, print_every=0),
                         on_step=lambda s: seen.append(s["sent"].joints.copy())).run()
    assert report.reason.startswith("camera lost") and report.steps == 6
    assert report.holds >= 5  # ~0.2 s of holding at 50 Hz before giving up
    held = arm.sent_pulses[-report.holds:]
    assert all(np.array_equal(p, arm.sent_pulses[-report.holds - 1]) for p in held)  # no motion
    np.testing.assert_allclose(arm.last.joints, seen[-1])


def test_a_stop_request_ends_the_episode():
    arm = DryRunArm()
    arm.connect()
    n = {"k": 0}

    def stop():
        n["k"] += 1
        return n["k"] > 3

    report = ControlLoop(arm, FakeCamera(), HoverPolicy(), IKSolver(backend="jax"), "hover",
                         LoopConfig(hz=100.0, print_every=0), stop=stop).run()
    assert report.reason == "stopped" and report.steps == 3
    with pytest.raises(ValueError, match="instruction"):
        ControlLoop(arm, FakeCamera(), HoverPolicy(), IKSolver(backend="jax"), "  ")


@pytest.fixture
def served_policy():
    s = PolicyServer(HoverPolicy, {"input_size": 32, "action_mode": "absolute", "chunk_len": 8,
                                   "name": "hover"}, TOKEN, port=0).start()
    yield f"ws://127.0.0.1:{s.port}"
    s.stop()


def test_serial_run_with_a_dying_camera_relaxes_the_arm(pty_core, capsys):
    from deploy import run_arm

    cam = Stream(fps=30)

    class CameraKiller(HoverPolicy):  # the phone goes away after the warm-up call and 2 plans
        def infer(self, *a, **kw):
            if self.calls == 2:
                threading.Thread(target=cam.stop).start()
            return super().infer(*a, **kw)

    server = PolicyServer(CameraKiller, {"input_size": 32, "action_mode": "absolute", "chunk_len": 8,
                                         "name": "hover"}, TOKEN, port=0).start()
    try:
        rc = run_arm.main(["--robot=serial", f"--port={pty_core.path}", f"--camera={cam.url}",
                           f"--policy=ws://127.0.0.1:{server.port}", f"--token={TOKEN}", "--instruction=hover",
                           "--ik=jax", "--hz=20", "--max-steps=400"])
    finally:
        server.stop()
    out = capsys.readouterr().out
    assert rc == 1 and "ended by camera lost" in out
    assert pty_core.core.s.rx_frames > 8  # it drove the arm (2 plans x horizon 4) before the camera died
    assert pty_core.mode() == RELAXED and not any(pty_core.core.s.output_us)


def test_a_signal_stops_the_arm_and_relaxes_it(pty_core, served_policy, tmp_path):
    cam = Stream(fps=30)
    env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "deploy/run_arm.py", "--robot=serial", f"--port={pty_core.path}",
                             f"--camera={cam.url}", f"--policy={served_policy}", f"--token={TOKEN}",
                             "--instruction=hover", "--ik=jax", "--hz=20", "--max-steps=100000"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("step   20"):
                proc.send_signal(signal.SIGTERM)
                break
        rest, _ = proc.communicate(timeout=60)
        out = "".join(lines) + rest
        assert proc.returncode == 0, out[-2000:]
        assert "ended by stopped" in out
        time.sleep(0.05)
        assert pty_core.mode() == RELAXED
    finally:
        if proc.poll() is None:
            proc.kill()
        cam.stop()
