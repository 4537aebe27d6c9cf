"""What a run folder says about itself, read without jax, Orbax or the model (train.py asks
before it imports them): the newest complete checkpoint step, a saved evaluation report that
matches the config's eval settings, its seed streams (training, validation, evaluation) and
trained tasks, the final loss of a finished run (train_summary.json, written by
training/console.py). Nothing here writes, and nothing here imports jax.
"""

from __future__ import annotations

import glob
import json
import os


def latest_step(workdir: str) -> int | None:
    """The newest complete checkpoint step in workdir/checkpoints, without importing Orbax
    (its folders are renamed to the bare step number only once complete)."""
    steps = [int(n) for n in os.listdir(os.path.join(workdir, "checkpoints")) if n.isdigit()] \
        if os.path.isdir(os.path.join(workdir, "checkpoints")) else []
    return max(steps) if steps else None


def saved_evaluation(config, step: int) -> str | None:
    """The newest report folder in workdir/eval written after checkpoint `step` with the
    config's eval settings (suite, episodes, envs, seed, ensembler), else None."""
    ckpt_time = os.path.getmtime(os.path.join(config.workdir, "checkpoints", str(step)))
    ev = config.eval
    for path in sorted(glob.glob(os.path.join(config.workdir, "eval", "*", "episodes.json")),
                       key=os.path.getmtime, reverse=True):
        if os.path.getmtime(path) < ckpt_time:
            break
        try:
            with open(path) as f:
                meta = json.load(f)["meta"]
        except (OSError, ValueError, KeyError):
            continue
        cells = meta.get("cells") or [""]
        if (meta.get("suites") == [ev.suite] and meta.get("episodes_per_task") == ev.episodes_per_task
                and meta.get("num_envs") == ev.num_envs and meta.get("seeds") == [eval_seed(config)]
                and str(cells[0]).startswith(str(ev.ensembler))):
            return os.path.dirname(path)
    return None


# Episode layouts come from three disjoint seed streams (tests/training/test_seeds.py checks it):
# training data from config.seed; held-out validation (open-loop episodes and the closed-loop
# curve) from config.seed + VAL_SEED_OFFSET; the final evaluation from config.eval.seed
# (configs/common.py: config.seed + EVAL_SEED_OFFSET). Recipes are chosen on validation only.
VAL_SEED_OFFSET = 100_000
EVAL_SEED_OFFSET = 200_000


def val_seed(config) -> int:
    """The held-out validation stream of a config: config.seed + VAL_SEED_OFFSET."""
    return int(config.get("seed", 7)) + VAL_SEED_OFFSET


def eval_seed(config) -> int:
    """The final evaluation's seed, of a ConfigDict or of a checkpoint's saved config (a dict):
    config.eval.seed, else config.seed + EVAL_SEED_OFFSET (disjoint from the run's training and
    validation episodes); 200007 for no config (the default seed 7)."""
    if config is None:
        return 7 + EVAL_SEED_OFFSET
    ev = config.get("eval") or {}
    seed = ev.get("seed", None) if hasattr(ev, "get") else None
    return int(seed) if seed is not None else int(config.get("seed", 7)) + EVAL_SEED_OFFSET


def trained_tasks(config) -> list[str] | None:
    """The tasks a config trains on when it cuts the suite (configs/sim.py:cpu), else None; of a
    ConfigDict or a checkpoint's saved config (a dict)."""
    c = config.get("collect") if config is not None else None
    only = c.get("tasks") if c else None
    if not only:
        return None
    return [t for t in only.split(",") if t] if isinstance(only, str) else list(only)


def final_loss_line(workdir: str, history: list, step: int | None = None) -> str | None:
    """From the run's history if it trained, else from train_summary.json if that was written
    at `step` (the run's latest checkpoint)."""
    rows = [r for r in history if r.get("kind", "train") == "train"]  # not the hooks' rows
    row = rows[-1] if rows else None
    if row is None and os.path.isfile(os.path.join(workdir, "train_summary.json")):
        try:
            with open(os.path.join(workdir, "train_summary.json")) as f:
                row = json.load(f)
        except (OSError, ValueError):
            row = None
        if row and step is not None and row.get("step") != step:
            row = None
    if not row:
        return None
    return (f"final loss {row['loss']:.4f} at micro-step {row['step']} (ce {row['ce']:.4f}, "
            f"l1 {row['l1']:.4f}, token accuracy {row['token_accuracy']:.3f})")
