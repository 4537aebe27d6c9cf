"""deploy/async_controller.py: the threaded loop runs async_queue's rules. A stop request ends
the episode while a policy call is still running; the executed plan of a consistent policy has
no gap and no repeat (alignment through the real thread); the per-step joint limit holds at the
seams; the stop-and-go baseline holds on every request tick; `run_arm.py --async` drives the
simulated arm with a policy slowed to 200 ms to success."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from deploy.arm import DryRunArm
from deploy.async_controller import AsyncControlLoop, AsyncLoopConfig
from deploy.ik import IKSolver

from .conftest import FakeCamera, HoverPolicy


class ClockPolicy:
    """Absolute poses planned along x: step k of the plan is x = 0.18 + 0.002 k, where the plan
    made after s executed actions starts at k = s (it learns s from `snapshot`). A correctly
    aligned queue executes k = 0, 1, 2, ... whatever the latency. Horizon 5 of 8."""

    action_mode, input_size, chunk_len, name = "absolute", 32, 8, "clock"

    def __init__(self, delay_s=0.0):
        self.delay_s, self.s, self.calls = delay_s, 0, 0
        self.release = threading.Event()
        self.release.set()

    def reset(self, new_task=False):
        pass

    def snapshot(self, executed):
        self.s = executed

    def infer(self, image, instruction, proprio=None):
        from evla_jax.export_runtime import PolicyStep

        self.release.wait()
        if self.delay_s:
            threading.Event().wait(self.delay_s)
        self.calls += 1
        k = self.s + np.arange(8)
        a = np.zeros((8, 7), np.float32)
        a[:, 0], a[:, 2], a[:, 6] = 0.18 + 0.002 * k, 0.15, 1.0
        return PolicyStep(actions=a, horizon=5, mad=np.zeros(8, np.float32), cont=a, disc=a,
                          confidence=np.ones_like(a), timing={"total_ms": 1e3 * self.delay_s})

    def close(self):
        pass


def _loop(policy, stop=lambda: False, sync=False, steps=40, hz=20.0, on_step=None):
    arm = DryRunArm()
    arm.connect()
    cfg = AsyncLoopConfig(hz=hz, max_steps=steps, print_every=0, sync=sync)
    return arm, AsyncControlLoop(arm, FakeCamera(), policy, IKSolver(backend="jax"), "move", cfg,
                                 stop=stop, on_step=on_step)


def test_a_stop_ends_the_episode_while_the_policy_is_still_running():
    pol = ClockPolicy()
    pol.release.clear()  # the policy never answers until released
    n = {"k": 0}

    def stop():
        n["k"] += 1
        return n["k"] > 3

    _, loop = _loop(pol, stop=stop)
    report = loop.run()
    try:
        assert report.reason == "stopped" and report.steps == 3
        assert pol.calls == 0  # the call was still in flight: the loop did not wait for it
        assert report.ticks_no_target == 3 and report.policy_calls == 1
    finally:
        pol.release.set()


def test_the_executed_plan_is_aligned_and_the_joint_step_limit_holds():
    seen = []
    arm, loop = _loop(ClockPolicy(delay_s=0.08), on_step=seen.append)
    prev = arm.last.joints.copy()
    report = loop.run()
    xs = [s["action"][0] for s in seen if s["fresh"]]
    k = np.round((np.asarray(xs) - 0.18) / 0.002)
    np.testing.assert_allclose(k, np.arange(len(k)), atol=1e-3)  # no gap, no repeat
    assert report.chunks >= 3 and len(xs) > 20 and report.skipped > 0  # chunks did arrive late
    limit = np.asarray(arm.safety.config.max_joint_step)
    for s in seen:
        q = s["sent"].joints
        assert np.all(np.abs(q - prev) <= limit + 2e-3)  # + the servo pulses' 1 us quantisation
        prev = q
    assert report.summary().count("without a new target") == 1


def test_stop_and_go_baseline_holds_on_every_request_and_async_holds_less():
    sync_arm, sync_loop = _loop(HoverPolicy(), sync=True, steps=30)
    rs = sync_loop.run()
    assert rs.mode == "sync" and rs.skipped == 0  # the arm waited: nothing of a chunk elapsed
    assert rs.ticks_no_target >= rs.policy_calls  # a request tick never has an action yet

    class SlowHover(HoverPolicy):
        def infer(self, *a, **kw):
            threading.Event().wait(0.08)
            return super().infer(*a, **kw)

    _, async_loop = _loop(SlowHover(), steps=30)
    ra = async_loop.run()
    _, sync2 = _loop(SlowHover(), sync=True, steps=30)
    rs2 = sync2.run()
    assert ra.no_target_fraction < rs2.no_target_fraction


def test_one_action_chunks_are_refused_for_async():
    class OneStep(HoverPolicy):
        chunk_len = 1

    with pytest.raises(ValueError, match="chunks longer than the latency"):
        _loop(OneStep())


@pytest.mark.slow  # about 2 minutes on 2 busy cores: the simulated arm in real time at 10 Hz
def test_run_arm_async_on_the_simulated_arm_with_a_200ms_policy(capsys, monkeypatch, tmp_path):
    import json

    from deploy import run_arm

    monkeypatch.delenv("EVLA_POLICY", raising=False)
    out_json = tmp_path / "report.json"
    args = ["--async", "--policy-delay-ms=200", "--sim-image-size=32", "--max-chunk-age=3", f"--report={out_json}"]
    assert run_arm.main(args) == 0
    out = capsys.readouterr().out
    assert "slowed to 200 ms" in out and "success: True" in out and "without a new target" in out
    rep = json.loads(out_json.read_text())
    assert rep["mode"] == "async" and rep["latency_ms"]["mean"] >= 200 and rep["chunks"] >= 3
    assert rep["ticks_no_target"] < rep["steps"] and rep["duration_s"] > 0
