"""The side of the training loop that faces the terminal: Ctrl-C, the compile message, and
metric reads that never stall the step.

  with CtrlC(ckpt_dir) as stop:   Ctrl-C once: `stop.interrupted` (and `stop.stop`) is set; the loop
                                  saves a checkpoint after the current step and raises
                                  TrainingInterrupted (train.py exits 130, without evaluating).
                                  Ctrl-C again: exit 130 at once; Orbax writes every checkpoint into
                                  a temporary folder renamed when complete, so the last complete one
                                  stays. SIGTERM only sets `stop.stop` (save, then return normally:
                                  schedulers and benchmarks/budget.py's BudgetStop rely on it).
  first_call(fn, args, stop)      the first call of a jitted function (trace + XLA compile, up to a
                                  minute) in a worker thread, so that Ctrl-C is answered meanwhile
  InFlight(on_done)               dispatched steps; one is reported done (bar, logged metrics) once
                                  the device has finished it, so reading metrics never waits for a
                                  step, and the host blocks only when `lead` steps are in flight

Nothing here knows the model, the data or the checkpoint format.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import threading
import time
from typing import Any, Callable

import jax

INTERRUPTED = 130


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C ended training; the message says what was saved and how to resume."""


def _stderr(msg: str) -> None:
    os.write(2, msg.encode())  # safe inside a signal handler (print may be mid-write)


class CtrlC:
    def __init__(self, checkpoint_dir: str = ""):
        self.checkpoint_dir = checkpoint_dir
        self.stop = False  # leave the loop after saving (SIGINT or SIGTERM)
        self.interrupted = False  # it was Ctrl-C: the run raises TrainingInterrupted
        self.compiling = False  # first_call is waiting: its own message says what happened
        self._old: dict = {}

    def __enter__(self):
        for sig, handler in ((signal.SIGINT, self._on_int), (signal.SIGTERM, self._on_term)):
            try:
                self._old[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread: signals stay with whoever has them
                pass
        return self

    def _on_int(self, signum, frame):
        if self.interrupted:
            where = f" in {self.checkpoint_dir}" if self.checkpoint_dir else ""
            _stderr(f"\nsecond Ctrl-C: exiting now; a checkpoint being written is dropped, the last "
                    f"complete one{where} is kept\n")
            os._exit(INTERRUPTED)
        self.interrupted = self.stop = True
        if not self.compiling:
            _stderr("\nCtrl-C: saving a checkpoint after this step, then exiting (Ctrl-C again to quit at once)\n")

    def _on_term(self, signum, frame):
        self.stop = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


def first_call(fn: Callable, args: tuple, stop: CtrlC, what: str = "the train step"):
    """fn(*args) in a worker thread; raises TrainingInterrupted if Ctrl-C comes first. (Python
    runs signal handlers between bytecodes of the main thread, never inside a C++ compile, so
    the main thread waits here instead.) The abandoned compile ends with the process."""
    out: dict = {}

    def work():
        try:
            out["value"] = fn(*args)
        except BaseException as e:  # re-raised in the caller's thread
            out["error"] = e

    worker = threading.Thread(target=work, name=f"compile {what}", daemon=True)
    worker.start()
    stop.compiling = True
    try:
        while worker.is_alive():
            worker.join(0.1)
            if stop.interrupted:
                raise TrainingInterrupted(f"interrupted while compiling {what}: nothing was trained in this "
                                          f"run" + (f" (the checkpoints in {stop.checkpoint_dir} are unchanged)"
                                                    if stop.checkpoint_dir else ""))
    finally:
        stop.compiling = False
    if "error" in out:
        raise out["error"]
    return out["value"]


def _ready(tree) -> bool:
    return all(x.is_ready() for x in jax.tree_util.tree_leaves(tree) if hasattr(x, "is_ready"))


class InFlight:
    """Steps dispatched to the device, oldest first. `on_done(step, metrics | None, t)` is
    called in step order once a step has finished: `metrics` (host NumPy, read without waiting)
    for the steps pushed with log=True, else None; `t` is when it was seen done."""

    def __init__(self, on_done: Callable[[int, Any, float], None], lead: int = 2):
        self.on_done, self.lead = on_done, max(int(lead), 1)
        self.queue: collections.deque = collections.deque()

    def push(self, step: int, metrics: Any, log: bool) -> None:
        self.queue.append((step, metrics, log))
        self._drain(self.lead)

    def flush(self) -> None:
        self._drain(0)

    def _drain(self, keep: int) -> None:
        while self.queue and (len(self.queue) > keep or _ready(self.queue[0][1])):
            step, metrics, log = self.queue.popleft()
            jax.block_until_ready(metrics)  # done already unless more than `keep` are in flight
            self.on_done(step, jax.device_get(metrics) if log else None, time.perf_counter())


def write_summary(workdir: str, row: dict, total_steps: int) -> str:
    """<workdir>/train_summary.json: the last logged metrics of a finished run (atomically), so
    a re-run of a finished run can still say its final loss."""
    path = os.path.join(workdir, "train_summary.json")
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump({"total_micro_steps": int(total_steps), "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                   **row}, f, indent=1)
    os.replace(tmp, path)
    return path
