"""The command-line entry points as a new user meets them, each run as a subprocess: exit status
and the one-line message for bad input; Ctrl-C (a real SIGINT) during train.py's compile, during
training, and twice; what a finished run says at its end and when it is run again.

The training runs use configs/sim.py:debug with synthetic batches (data.fake) and the suite's
persistent XLA cache, so only the first compile of the train step costs time."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.environ.get("EVLA_TEST_JAX_CACHE", os.path.join("/tmp", "evla_jax_test_cache"))
ENV = {"PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu", "CUDA_VISIBLE_DEVICES": "",
       "JAX_COMPILATION_CACHE_DIR": CACHE, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
       "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


def _env(**extra):
    e = dict(os.environ, **ENV)
    e.pop("EVLA_DEBUG", None)
    e.update(extra)
    return e


def run(args, timeout=300, **extra_env):
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=_env(**extra_env), capture_output=True,
                          text=True, timeout=timeout)


def one_line(stderr: str, prog: str) -> str:
    """The single line the entry point wrote about the problem; no traceback around it."""
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [ln for ln in stderr.splitlines() if ln.startswith(f"{prog}: ")]
    assert len(lines) == 1, stderr[-3000:]
    return lines[0]


class Live:
    """A subprocess whose stdout and stderr are collected as they come."""

    def __init__(self, args, **extra_env):
        self.p = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=_env(**extra_env), text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=1)
        self.out, self.err = [], []
        self._threads = [threading.Thread(target=self._read, args=(s, b), daemon=True)
                         for s, b in ((self.p.stdout, self.out), (self.p.stderr, self.err))]
        for t in self._threads:
            t.start()

    @staticmethod
    def _read(stream, buf):
        for chunk in iter(lambda: stream.read(1), ""):
            buf.append(chunk)

    @property
    def text(self):
        return "".join(self.out) + "".join(self.err)

    def wait_until(self, cond, timeout=600, what=""):
        t0 = time.monotonic()
        while not cond():
            if self.p.poll() is not None:
                time.sleep(0.2)
                if cond():
                    return
                raise AssertionError(f"exited {self.p.returncode} before {what}:\n{self.text[-3000:]}")
            if time.monotonic() - t0 > timeout:
                self.p.kill()
                raise AssertionError(f"timed out waiting for {what}:\n{self.text[-3000:]}")
            time.sleep(0.05)

    def finish(self, timeout=300):
        rc = self.p.wait(timeout)
        for t in self._threads:
            t.join(5)
        return rc, "".join(self.out), "".join(self.err)


def train_args(workdir, steps, batch_size=2, save_every=2):
    return ["train.py", "--config=configs/sim.py:debug", "--config.data.fake=True",
            f"--config.workdir={workdir}", f"--config.train.steps={steps}",
            f"--config.optim.total_steps={max(steps, 1000)}", f"--config.train.save_every={save_every}",
            "--config.train.log_every=1", f"--config.train.batch_size={batch_size}"]


def complete_steps(workdir):
    d = os.path.join(workdir, "checkpoints")
    return sorted(int(n) for n in os.listdir(d) if n.isdigit()) if os.path.isdir(d) else []


# ----------------------------------------------------------------------------- bad input, one line


def test_missing_config_file_is_one_line_before_the_imports(tmp_path):
    p = run(["train.py", f"--config={tmp_path}/nope.py"], timeout=60)
    assert p.returncode == 2
    line = one_line(p.stderr, "train.py")
    assert "no config file" in line and "nope.py" in line and "--config=configs/sim.py" in line


def test_eval_checkpoint_folder_that_does_not_exist(tmp_path):
    p = run(["eval.py", f"--checkpoint={tmp_path}/no_run"], timeout=120)
    assert p.returncode == 1
    line = one_line(p.stderr, "eval.py")
    assert f"--checkpoint={tmp_path}/no_run: no such folder" in line and "python train.py" in line
    debug = run(["eval.py", f"--checkpoint={tmp_path}/no_run", "--debug"], timeout=120)
    assert debug.returncode == 1 and "Traceback" in debug.stderr
    assert not os.path.exists(tmp_path / "no_run")  # nothing created on the way


def test_run_arm_serial_port_that_does_not_exist_is_checked_first(tmp_path):
    port = str(tmp_path / "ttyACM_missing")
    p = run(["deploy/run_arm.py", "--robot=serial", f"--port={port}"], timeout=120)  # no --camera either
    assert p.returncode == 1
    line = one_line(p.stderr, "run_arm.py")
    assert f"serial port {port} does not exist" in line and "--port" in line and "LinkLost" not in p.stderr
    debug = run(["deploy/run_arm.py", "--robot=serial", f"--port={port}"], timeout=120, EVLA_DEBUG="1")
    assert debug.returncode == 1 and "Traceback" in debug.stderr


def test_run_arm_policy_folder_that_does_not_exist(tmp_path):
    p = run(["deploy/run_arm.py", f"--policy={tmp_path}/no_export"], timeout=120)
    assert p.returncode == 1
    line = one_line(p.stderr, "run_arm.py")
    assert "no such folder" in line and "python -m evla_jax.export" in line


def test_export_and_collect_report_bad_arguments_in_one_line(tmp_path):
    p = run(["-m", "evla_jax.export", f"--checkpoint={tmp_path}/no_run", f"--out={tmp_path}/x"], timeout=180)
    assert p.returncode == 1
    assert "no such folder" in one_line(p.stderr, "evla_jax.export")
    p = run(["-m", "evla_jax.sim.collect", "--tasks=no_such_task", f"--out={tmp_path}/d", "--episodes=1"],
            timeout=180)
    assert p.returncode == 1
    assert "'real/no_such_task'" in one_line(p.stderr, "evla_jax.sim.collect")
    assert "Failed to import" not in p.stdout + p.stderr


# ----------------------------------------------------------------------------- a finished run


def _fake_finished_run(workdir, steps=4, eval_meta=None):
    """The files a finished run leaves (no model needed: train.py reads only these)."""
    os.makedirs(os.path.join(workdir, "checkpoints", str(steps)))
    with open(os.path.join(workdir, "train_summary.json"), "w") as f:
        json.dump({"step": steps, "loss": 1.25, "ce": 1.0, "l1": 0.25, "token_accuracy": 0.5}, f)
    if eval_meta is not None:
        run_dir = os.path.join(workdir, "eval", "eval_20260101_000000")
        os.makedirs(run_dir)
        with open(os.path.join(run_dir, "episodes.json"), "w") as f:
            json.dump({"meta": eval_meta, "episodes": []}, f)
        with open(os.path.join(run_dir, "results.md"), "w") as f:
            f.write("# eval\n\n{}\n\n| cell | success |\n|---|---|\n| real/adahorizon | 3/12 |\n")
        return run_dir


def test_rerunning_a_finished_run_says_so_and_shows_its_saved_evaluation(tmp_path):
    wd = str(tmp_path / "run")
    # what configs/sim.py:debug evaluates with (suite real, 1 episode per task, 2 envs, the evaluation seed 7 + 200000)
    report = _fake_finished_run(wd, 4, {"suites": ["real"], "cells": ["adahorizon"], "episodes_per_task": 1,
                                        "num_envs": 2, "seeds": [200007]})
    p = run(["train.py", "--config=configs/sim.py:debug", f"--config.workdir={wd}", "--config.train.steps=4"],
            timeout=60)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "training already complete: step 4 of 4" in p.stdout
    assert "final loss 1.2500 at micro-step 4" in p.stdout
    assert "| real/adahorizon | 3/12 |" in p.stdout and f"evaluation reports (saved): {report}" in p.stdout
    assert "python eval.py" in p.stdout


def test_a_saved_evaluation_with_other_settings_is_not_reused(tmp_path):
    wd = str(tmp_path / "run")
    _fake_finished_run(wd, 4, {"suites": ["real"], "cells": ["adahorizon"], "episodes_per_task": 50,
                               "num_envs": 2, "seeds": [200007]})
    from configs.sim import get_config
    from evla_jax.recipes.run_status import final_loss_line, saved_evaluation

    cfg = get_config("debug")
    cfg.workdir = wd
    assert saved_evaluation(cfg, 4) is None  # 50 episodes per task saved, the config asks for 1
    cfg.eval.episodes_per_task = 50
    assert saved_evaluation(cfg, 4) == os.path.join(wd, "eval", "eval_20260101_000000")
    cfg.seed = 8
    assert saved_evaluation(cfg, 4) is None
    assert "final loss 1.2500" in final_loss_line(wd, [], 4)
    assert final_loss_line(wd, [], 6) is None  # a summary of an earlier finish is not this run's


# ----------------------------------------------------------------------------- Ctrl-C


def test_ctrl_c_while_compiling_exits_130_with_one_line(tmp_path):
    wd = str(tmp_path / "run")
    live = Live(train_args(wd, 50, batch_size=3))  # a batch size no other test compiles: never cached
    live.wait_until(lambda: "compiling the train step" in live.text, what="the compile message")
    live.p.send_signal(signal.SIGINT)
    rc, out, err = live.finish(120)
    assert rc == 130, out + err
    line = one_line(err, "train.py")
    assert "interrupted while compiling the train step: nothing was trained" in line
    assert complete_steps(wd) == []


@pytest.mark.slow
def test_ctrl_c_saves_and_exits_130_twice_exits_at_once_and_the_run_resumes(tmp_path):
    from evla_jax.checkpoints import Checkpointer

    wd = str(tmp_path / "run")
    # 1. one Ctrl-C once training runs: a checkpoint of the current step, exit 130, no evaluation
    live = Live(train_args(wd, 400))
    live.wait_until(lambda: 2 in complete_steps(wd), what="the first checkpoint")
    live.p.send_signal(signal.SIGINT)
    rc, out, err = live.finish()
    assert rc == 130, out + err
    line = one_line(err, "train.py")
    assert line.startswith("train.py: interrupted at micro-step ") and "checkpoint saved in" in line
    stopped_at = int(line.split("micro-step ")[1].split()[0])
    assert stopped_at in complete_steps(wd) and "final loss" not in out
    assert not os.path.exists(os.path.join(wd, "train_summary.json"))
    # 2. resumed; Ctrl-C twice: the second one does not wait for the checkpoint being written
    live = Live(train_args(wd, 400))
    live.wait_until(lambda: any(s > stopped_at for s in complete_steps(wd)), what="a checkpoint after resuming")
    live.p.send_signal(signal.SIGINT)
    live.wait_until(lambda: "Ctrl-C: saving a checkpoint" in "".join(live.err), what="the Ctrl-C notice")
    live.p.send_signal(signal.SIGINT)
    rc, out, err = live.finish()
    assert rc == 130, out + err
    assert f"resumed from {wd}/checkpoints at micro-step {stopped_at}" in out
    assert "second Ctrl-C: exiting now" in err and "Traceback" not in err
    # every complete step folder restores; an unfinished one is not among them
    steps = complete_steps(wd)
    ckpt = Checkpointer(os.path.join(wd, "checkpoints"), async_save=False)
    assert ckpt.latest_step() == steps[-1]
    for s in steps:
        assert ckpt.restore_metadata(s)["data"]["position"] == s
    ckpt.close()
    # 3. the run finishes from the last complete checkpoint and says where things are
    p = run(train_args(wd, steps[-1] + 1), timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"resumed from {wd}/checkpoints at micro-step {steps[-1]}" in p.stdout
    assert "final loss " in p.stdout and f"at micro-step {steps[-1] + 1}" in p.stdout
    assert f"checkpoints: {wd}/checkpoints" in p.stdout
    # 4. and run again, it says it is complete without loading anything
    p = run(train_args(wd, steps[-1] + 1), timeout=60)
    assert p.returncode == 0 and f"training already complete: step {steps[-1] + 1}" in p.stdout
