"""A wall-clock budget for a benchmark stage that trains, and the stage helpers the GPU scripts
share (benchmarks/gpu_recipe.py).

BudgetStop counts from the moment the block is entered, so the model's build and first compile
are inside the budget: what a device call's stage has. The trainer's own train.time_budget_s
counts from its first step (the run folder's "save and stop"); use it where that is the budget.
Nothing here imports jax.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time


def write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=str)
    os.replace(tmp, path)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class BudgetStop:
    """From `seconds` on, SIGTERM this process every 2 s until the block ends: the trainer's own
    SIGTERM handler (training/console.py) then saves a checkpoint after the current step and stops. Signals that land
    outside the trainer (before it starts, after it returns) only count here."""

    def __init__(self, seconds: float):
        self.seconds, self.sent, self.caught = max(0.0, seconds), 0, 0
        self._done = threading.Event()

    def _run(self):
        if self._done.wait(self.seconds):
            return
        while not self._done.is_set():
            self.sent += 1
            os.kill(os.getpid(), signal.SIGTERM)
            self._done.wait(2.0)

    def _handle(self, signum, frame):
        self.caught += 1

    def __enter__(self):
        self._old = signal.signal(signal.SIGTERM, self._handle)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._done.set()
        self._thread.join()
        time.sleep(0.05)  # a signal still pending runs our handler, not the default one
        signal.signal(signal.SIGTERM, self._old)
