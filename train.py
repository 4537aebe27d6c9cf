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

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from evla_jax import cli  # noqa: E402  (first: quiets the imports below)

cli.quiet()
cli.check_config_flag(default="configs/sim.py")

from evla_jax.recipes.run_status import final_loss_line, latest_step, saved_evaluation  # noqa: E402

from absl import flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", "configs/sim.py", "Training config file.")
_DISTRIBUTED = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() first.")
flags.DEFINE_bool("debug", False, "Show tracebacks instead of one-line errors (or EVLA_DEBUG=1).")


def already_complete(config) -> bool:
    """True when the run in config.workdir is finished and its evaluation (if any) is saved:
    say so and show it, instead of restoring the model and evaluating again."""
    step = latest_step(config.workdir)
    total = int(config.train.steps) * int(config.optim.grad_accum)
    if step is None or step < total:
        return False
    print(f"training already complete: step {step} of {total} in {os.path.abspath(config.workdir)}/checkpoints"
          " (raise --config.train.steps to train further, or pick another --config.workdir)")
    line = final_loss_line(config.workdir, [], step)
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
    cli.check_workdir(config.workdir)  # before collecting data or compiling anything
    if jax_process_count_is_one() and already_complete(config):
        return 0
    cli.host_devices(config.train.get("host_devices", 0))
    import jax

    if _DISTRIBUTED.value:
        jax.distributed.initialize()
    from evla_jax.training.console import TrainingInterrupted
    from evla_jax.recipes.pipeline import train_from_config

    try:
        result = train_from_config(config)
    except TrainingInterrupted:
        raise  # its message says what was saved
    except KeyboardInterrupt:  # Ctrl-C outside the training loop: say what state the run is in
        step, total = latest_step(config.workdir), int(config.train.steps) * int(config.optim.grad_accum)
        if step is not None and step >= total:
            raise KeyboardInterrupt(f"interrupted during the evaluation; training is complete (step {step} in "
                                    f"{config.workdir}/checkpoints): evaluate it with python eval.py "
                                    f"--checkpoint={config.workdir}") from None
        if step is None:
            raise KeyboardInterrupt("interrupted before the first checkpoint: nothing was saved; run the "
                                    "same command to start again") from None
        raise KeyboardInterrupt(f"interrupted; the last checkpoint is step {step} of {total} in "
                                f"{config.workdir}/checkpoints: run the same command to resume") from None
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
