"""Train EverydayVLA.

  python train.py --config=configs/sim.py                 # the embedded default (CPU or GPU)
  python train.py --config=configs/libero.py:spatial \
      --config.data.data_dir=/data/modified_libero_rlds --config.init_from=ckpts/openvla-7b
  python train.py --config=configs/libero.py:debug --config.train.steps=5

Any config field can be overridden with --config.FIELD=VALUE. A run resumes from the latest
checkpoint in --config.workdir; a finished run says so and shows its saved evaluation instead of
redoing it. Ctrl-C saves a checkpoint and exits with status 130 (no evaluation); a second Ctrl-C
exits at once, keeping the last complete checkpoint. Errors are one line; --debug (or
EVLA_DEBUG=1) shows the traceback. On several hosts, launch one process per host with the usual
JAX environment (coordinator address, process count/id) and --distributed.
"""

from __future__ import annotations

import glob
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from evla_jax import cli  # noqa: E402  (first: quiets the imports below)

cli.quiet()
cli.check_config_flag(default="configs/sim.py")

from absl import flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", "configs/sim.py", "Training config file.")
_DISTRIBUTED = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() first.")
flags.DEFINE_bool("debug", False, "Show tracebacks instead of one-line errors (or EVLA_DEBUG=1).")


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
                and meta.get("num_envs") == ev.num_envs and meta.get("seeds") == [config.seed]
                and str(cells[0]).startswith(str(ev.ensembler))):
            return os.path.dirname(path)
    return None


def final_loss_line(workdir: str, history: list) -> str | None:
    row = history[-1] if history else None
    if row is None and os.path.isfile(os.path.join(workdir, "train_summary.json")):
        with open(os.path.join(workdir, "train_summary.json")) as f:
            row = json.load(f)
    if not row:
        return None
    return (f"final loss {row['loss']:.4f} at micro-step {row['step']} (ce {row['ce']:.4f}, "
            f"l1 {row['l1']:.4f}, token accuracy {row['token_accuracy']:.3f})")


def already_complete(config) -> bool:
    """True when the run in config.workdir is finished and its evaluation (if any) is saved:
    say so and show it, instead of restoring the model and evaluating again."""
    step = latest_step(config.workdir)
    total = int(config.train.steps) * int(config.optim.grad_accum)
    if step is None or step < total:
        return False
    print(f"training already complete: step {step} of {total} in {os.path.abspath(config.workdir)}/checkpoints"
          " (raise --config.train.steps to train further, or pick another --config.workdir)")
    line = final_loss_line(config.workdir, [])
    if line:
        print(line)
    if not config.eval.enabled or config.data.fake:
        return True
    report = saved_evaluation(config, step)
    if report is None:
        print(f"no saved evaluation of step {step} with these eval settings in {config.workdir}/eval: "
              "evaluating now")
        return False
    with open(os.path.join(report, "results.md")) as f:  # its title and JSON meta line left out
        print("\n".join(ln for ln in f.read().strip().splitlines()[1:] if not ln.startswith("{")).strip())
    print(f"evaluation reports (saved): {report}\nto evaluate again: python eval.py "
          f"--checkpoint={config.workdir} --ensemblers={config.eval.ensembler} "
          f"--suites={config.eval.suite} --episodes_per_task={config.eval.episodes_per_task}")
    return True


def main(argv):
    del argv
    config = _CONFIG.value
    if jax_process_count_is_one() and already_complete(config):
        return 0
    import jax

    if _DISTRIBUTED.value:
        jax.distributed.initialize()
    from evla_jax.training.pipeline import train_from_config

    result = train_from_config(config)
    line = final_loss_line(config.workdir, result["train"].get("history", []))
    print(line or "no training step was run")
    print(f"checkpoints: {os.path.abspath(config.workdir)}/checkpoints")
    if result.get("eval"):
        print(result["eval"]["summary"])
        if result["eval"].get("run_dir"):
            print(f"evaluation reports: {result['eval']['run_dir']}")
    return 0


def jax_process_count_is_one() -> bool:
    """The finished-run shortcut reads the local disk; on several hosts every process must
    take the same path, so it is used only for single-process runs."""
    return not _DISTRIBUTED.value


if __name__ == "__main__":
    cli.run_absl(main, "train.py")
