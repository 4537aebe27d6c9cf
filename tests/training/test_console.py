"""training/console.py: metrics are read in step order and only from finished steps, with at
most `lead` steps in flight; Ctrl-C in the training loop (a real SIGINT to this process) saves
the current step, with its data stream position, and raises TrainingInterrupted. (Resuming from
such a checkpoint is test_training.py's exact-resume test; tests/test_entry_points.py resumes an
interrupted train.py.)"""

from __future__ import annotations

import os
import signal
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.training import console, trainer
from evla_jax.checkpoints import Checkpointer
from tests.training.configs_for_tests import debug_config


def test_inflight_reports_steps_in_order_with_logged_metrics_only():
    seen = []
    f = jax.jit(lambda x: {"loss": x * 2.0, "ce": x + 1.0})
    inflight = console.InFlight(lambda step, m, t: seen.append((step, m)), lead=2)
    for step in range(1, 8):
        inflight.push(step, f(jnp.float32(step)), log=step % 3 == 0)
        assert len(inflight.queue) <= 2  # the host never runs more than `lead` steps ahead
        assert [s for s, _ in seen] == list(range(1, step - len(inflight.queue) + 1))
    inflight.flush()
    assert [s for s, _ in seen] == list(range(1, 8)) and not inflight.queue
    logged = {s: m for s, m in seen if m is not None}
    assert sorted(logged) == [3, 6]
    for s, m in logged.items():
        assert isinstance(m["loss"], np.ndarray)  # read to the host
        np.testing.assert_allclose([m["loss"], m["ce"]], [2.0 * s, s + 1.0])


def test_first_call_returns_the_value_and_reraises_errors():
    stop = console.CtrlC()
    assert console.first_call(lambda a, b: a + b, (2, 3), stop) == 5
    with pytest.raises(ZeroDivisionError):
        console.first_call(lambda: 1 / 0, (), stop)


def test_ctrl_c_in_the_loop_saves_this_step_and_raises(tmp_path):
    cfg = debug_config(str(tmp_path / "run"), steps=40)
    cfg.train.save_every = 2
    ckdir = os.path.join(cfg.workdir, "checkpoints")

    def ctrl_c_after_the_first_checkpoint():
        t0 = time.monotonic()
        while not os.path.isdir(os.path.join(ckdir, "2")) and time.monotonic() - t0 < 600:
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=ctrl_c_after_the_first_checkpoint, daemon=True).start()
    logs = []
    with pytest.raises(console.TrainingInterrupted, match=r"interrupted at micro-step (\d+) of 40") as e:
        trainer.run(cfg, progress=False, log=logs.append)
    stopped = int(str(e.value).split("micro-step ")[1].split()[0])
    assert 2 <= stopped < 40 and "compiling the train step..." in logs
    assert not isinstance(getattr(signal.getsignal(signal.SIGINT), "__self__", None), console.CtrlC)
    ckpt = Checkpointer(ckdir, async_save=False)
    assert ckpt.latest_step() == stopped
    assert ckpt.restore_metadata(stopped)["data"]["position"] == stopped  # the stream position too
    ckpt.close()
    assert not os.path.exists(os.path.join(cfg.workdir, "train_summary.json"))  # not finished
