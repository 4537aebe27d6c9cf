"""Evaluate a trained policy in the arm's twin (or in LIBERO), sweeping ensemblers and thresholds.

  python eval.py --config=configs/sim.py --checkpoint=runs/sim_cpu \
      --ensemblers=cont,ar,adahorizon,act_temporal,cogact,hybridvla \
      --thresholds=0.01,0.02,0.03,0.05,0.08 --episodes_per_task=100 --seeds=200007 --num_envs=256
  python eval.py --checkpoint=runs/sim_cpu --suites=generalization        # paper Table III's five suites
  python eval.py --policy=expert --episodes_per_task=10               # the scripted expert (sanity)
  python eval.py --benchmark=libero --checkpoint=runs/libero_spatial --libero_suites=libero_spatial

Options: an ensembler may carry options as name:key=value:key=value (e.g. hybridvla:theta=0.967).
--thresholds turns every adahorizon entry into one cell per threshold, evaluated in the same
batches (per-env state rows of one compiled program). --backend=auto picks MuJoCo C on CPU hosts
and the jitted MJX scan on accelerators. Reports (episodes.json, results.md, plots/, videos/) go
to --out/--name (default <the checkpoint's run folder>/eval/eval_<time>, else
<config.workdir>/eval/...). --config supplies defaults from its
`eval` section (suite, episodes_per_task, num_envs, ensembler) and its workdir.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from evla_jax import cli  # noqa: E402  (first: quiets the imports below)

cli.quiet()
cli.check_config_flag()

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from evla_jax.actions.names import NAMES, PAPER_NAMES  # noqa: E402  (no jax import)
from evla_jax.recipes.run_status import eval_seed, trained_tasks  # noqa: E402  (no jax import)

ALL = ",".join(PAPER_NAMES)  # paper Table IV; any of evla_jax/actions/names.py NAMES may be named
_CONFIG = config_flags.DEFINE_config_file("config", None, "Training config (defaults for eval and workdir).")
_CKPT = flags.DEFINE_string("checkpoint", None, "Run workdir or its checkpoints/ folder (policy=vla).")
_STEP = flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest).", lower_bound=0)
_POLICY = flags.DEFINE_enum("policy", "vla", ["vla", "expert", "zero"], "What to evaluate.")
_BENCH = flags.DEFINE_enum("benchmark", "sim", ["sim", "libero"], "The arm's twin or LIBERO.")
_ENS = flags.DEFINE_string("ensemblers", None, f"Comma-separated ensemblers (default: {ALL}; any of "
                           f"{', '.join(NAMES)}, e.g. adahorizon_norm:source=cont).")
_THR = flags.DEFINE_string("thresholds", "", "AdaHorizon threshold grid, e.g. 0.01,0.03,0.05.")
_SUITES = flags.DEFINE_string("suites", None, "Suites (Table III names) or 'generalization'.")
_TASKS = flags.DEFINE_string("tasks", "", "Only these task names (comma-separated).")
_SEEDS = flags.DEFINE_string("seeds", "", "Comma-separated seeds (default: the config's evaluation seed, "
                             "config.seed + 200000, disjoint from the training and validation episodes).")
_EPISODES = flags.DEFINE_integer("episodes_per_task", None, "Episodes per task, cell and seed.", lower_bound=1)
_NUM_ENVS = flags.DEFINE_integer("num_envs", None, "Environments per batch.", lower_bound=1)
_BACKEND = flags.DEFINE_enum("backend", "auto", ["auto", "cpu", "mjx"], "Rollout path.")
_RENDER = flags.DEFINE_integer("render_size", 0, "Camera image size (0: the policy's image size).", lower_bound=0)
_LAYOUT = flags.DEFINE_enum("serving_layout", "auto", ["auto", "fused", "int8", "int4", "fp8", "as_trained"],
                            "The policy's serving layout (auto: what export.py serves, evla_jax/serving.py).")
_MAX_STEPS = flags.DEFINE_integer("max_steps", 0, "Cap every task's episode length (0: the task's).", lower_bound=0)
_BLIND = flags.DEFINE_bool("blind", False, "Also run the blind control: the same episodes with every camera image "
                           "taken from another layout of the same task (cells '<ensembler> (blind)').")
_VIDEOS = flags.DEFINE_integer("videos", 2, "Sample episodes per cell saved as gifs (first task).", lower_bound=0)
_OUT = flags.DEFINE_string("out", None, "Folder for run folders (default: <the checkpoint's run folder>/eval, else <workdir>/eval).")
_NAME = flags.DEFINE_string("name", None, "Run folder name (default eval_<time>).")
_LIBERO = flags.DEFINE_string("libero_suites", "libero_spatial", "LIBERO suites (benchmark=libero).")
_LORDER = flags.DEFINE_enum("libero_order", "trial", ["trial", "task"], "LIBERO job order: trial 0 of every "
                             "task, then trial 1, ... (a cut run is a balanced sample), or OFT's task by task.")
_LTASKS = flags.DEFINE_string("libero_tasks", "", "Comma-separated task indices of each LIBERO suite (default: all).")
_TRIALS = flags.DEFINE_integer("trials", 50, "LIBERO trials per task.", lower_bound=1)
_WORKERS = flags.DEFINE_integer("workers", 0, "LIBERO worker processes (0: one per core).", lower_bound=0)
flags.DEFINE_bool("debug", False, "Show tracebacks instead of one-line errors (or EVLA_DEBUG=1).")


def _numbers(kind):
    def ok(text):
        try:
            [kind(x) for x in text.split(",") if x.strip()]
        except ValueError:
            return False
        return True
    return ok


# checked while the flags are parsed: one line naming the flag (exit 2), before any import or work
flags.register_validator("seeds", _numbers(int), message="--seeds takes comma-separated integers, e.g. "
                         "--seeds=200007,200008")
flags.register_validator("thresholds", _numbers(float), message="--thresholds takes comma-separated numbers, "
                         "e.g. --thresholds=0.01,0.03,0.05")


def parse_ensemblers(text: str):
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, *opts = item.split(":")
        cfg = {"name": name}
        for o in opts:
            k, _, v = o.partition("=")
            try:
                cfg[k] = int(v) if v.lstrip("-").isdigit() else float(v)
            except ValueError:
                cfg[k] = v
        out.append(cfg)
    return out


def _floats(text):
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv):
    del argv
    cfg = _CONFIG.value
    ev = cfg.get("eval", {}) if cfg is not None else {}
    ckpt = _CKPT.value or (cfg.workdir if cfg is not None else None)
    # the reports go beside the policy they evaluate: the checkpoint's run folder (its workdir, also
    # when --checkpoint names its checkpoints/ folder), else the config's workdir, else runs/eval
    if _CKPT.value and _POLICY.value == "vla":
        run_dir = os.path.normpath(_CKPT.value)
        workdir = os.path.dirname(run_dir) if os.path.basename(run_dir) == "checkpoints" else run_dir
    else:
        workdir = cfg.workdir if cfg is not None else "runs/eval"
    out = _OUT.value or os.path.join(workdir, "eval")
    seeds = [int(s) for s in _SEEDS.value.split(",") if s.strip()]
    if ckpt and (_POLICY.value == "vla" or _BENCH.value == "libero") and not os.path.isdir(ckpt):
        what = f"--checkpoint={ckpt}" if _CKPT.value else f"the config's workdir {ckpt} (no --checkpoint)"
        raise ValueError(f"{what}: no such folder; train first (python train.py --config=...) or pass "
                         f"--checkpoint=a run's workdir (e.g. runs/sim_cpu) or its checkpoints/ folder")
    from evla_jax.evaluation import policy as P
    from evla_jax.evaluation import report, rollout, sweep

    if _BENCH.value == "libero":
        from evla_jax.evaluation import libero

        if not ckpt:
            raise app.UsageError("--checkpoint=DIR is required for --benchmark=libero")
        # every episode goes to <out>/<name>/episodes_log.jsonl as it ends: rerun with the same
        # --name (and settings) to resume an interrupted evaluation
        name = _NAME.value or time.strftime("eval_%Y%m%d_%H%M%S")
        try:
            ltasks = [int(t) for t in _LTASKS.value.split(",") if t.strip()] or None
        except ValueError:
            raise app.UsageError(f"--libero_tasks={_LTASKS.value!r}: comma-separated task indices, e.g. 0,1,2")
        res = libero.run_libero(ckpt, suites=_LIBERO.value.split(","), trials=_TRIALS.value,
                                ensemblers=parse_ensemblers(_ENS.value or "adahorizon"),
                                seed=seeds[0] if seeds else eval_seed(cfg), tasks=ltasks,
                                workers=_WORKERS.value or None, out_dir=out, name=name, step=_STEP.value,
                                log_path=os.path.join(out, name, "episodes_log.jsonl"), order=_LORDER.value)
        print(res["summary"])
        print(f"reports: {res['run_dir']}")
        return
    if _POLICY.value == "vla":
        if not ckpt:
            raise app.UsageError("--checkpoint=DIR (or --config with a workdir) is required for --policy=vla")
        policy = P.load_policy(ckpt, step=_STEP.value, render_size=_RENDER.value or None,
                               serving_layout=_LAYOUT.value)
    else:
        policy = P.ExpertPolicy() if _POLICY.value == "expert" else P.ZeroPolicy()
    # without --config, the checkpoint's own saved config says the run's seeds and tasks
    run_cfg = cfg if cfg is not None else getattr(policy, "run_config", None)
    if cfg is None and isinstance(run_cfg, dict):  # ... and its evaluation settings (episodes, envs, backend)
        ev = run_cfg.get("eval") or {}
    if not seeds:
        seeds = [eval_seed(run_cfg)]
    suites = _SUITES.value or ev.get("suite", "in_distribution")
    suites = list(rollout.GENERALIZATION) if suites == "generalization" else suites.split(",")
    ens = parse_ensemblers(_ENS.value or ALL)
    cells = sweep.make_cells(ens, _floats(_THR.value) or None)
    run = lambda p, videos: sweep.run_sweep(  # noqa: E731
        p, suites, cells, episodes_per_task=_EPISODES.value or ev.get("episodes_per_task", 10),
        num_envs=_NUM_ENVS.value or ev.get("num_envs", 32), seeds=seeds,
        backend=_BACKEND.value if _BACKEND.value != "auto" else ev.get("backend", "auto"),
        max_steps=_MAX_STEPS.value or None, videos=videos, render_size=_RENDER.value or None,
        tasks=[t for t in _TASKS.value.split(",") if t] or (
            trained_tasks(run_cfg) if all(rollout.resolve_suite(x) == "real" for x in suites) else None))
    result = run(policy, _VIDEOS.value)
    if _BLIND.value:  # the same episodes, each image from another layout of the same task
        from evla_jax.evaluation import mark_blind

        result.records.extend(mark_blind(run(P.BlindPolicy(policy), 0).records))
    result.meta.update(checkpoint=os.path.abspath(ckpt) if ckpt and _POLICY.value == "vla" else None,
                       command=" ".join(sys.argv))
    run_dir = report.write_report(out, result, _NAME.value)
    print(report.markdown(result.records))
    print(f"reports: {run_dir}")


if __name__ == "__main__":
    cli.run_absl(main, "eval.py")
