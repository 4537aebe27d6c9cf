"""The paper's evidence re-measured in the twin with a trained policy (issue 25), one resumable run.

  python benchmarks/evidence.py --checkpoint runs/sim_cpu --out runs/sim_cpu/evidence      # CPU
  python benchmarks/evidence.py --platform gpu --checkpoint RUN --out $OUT/evidence \
      --budget iv=240,iii=120,thresholds=150,quality=60 --time_budget_s 560                 # GPU
  python benchmarks/evidence.py --report --out runs/sim_cpu/evidence       # tables from the log only

Stages (--tables, in this order):
  iv          the six ensemblers on the in-distribution suite, >= 500 episodes per cell by default
  iii         AdaHorizon on ood_tasks, ood_environments, static and dynamic distractors (>= 200
              each); the in-distribution row is Table IV's AdaHorizon cell (same policy, seeds);
              --iii_ensemblers adds others on the same episodes (e.g. adahorizon,cont)
  thresholds  the Calibrator (evla_jax/actions/calibrate.py) on VALIDATION seeds, then the grid
              threshold x replan threshold x min_actions (+ the Calibrator's pick) on the
              evaluation seeds; the threshold is a per-env state row of one compiled program, each
              (replan, min_actions) pair one ensembler group of the same batch
  quality     Table IV again at earlier checkpoints of the run (--quality_steps)
Seeds: round r of every stage runs seed eval_seed(config) + r (recipes/pipeline.py: the
evaluation stream, disjoint from training and validation), episodes 0..per_cell-1, the same in
every cell and checkpoint (paired). Tasks: --tasks, default the run's trained tasks (eval_tasks).

Cells by name with options (issue 40): --ensemblers cont,act_temporal,adahorizon,adahorizon_norm,
adahorizon_norm:source=cont,adahorizon_norm:threshold=calibrated,act_temporal:source=disc,act_decay,
cogact_norm (names: evla_jax/actions/names.py; the statistics of the normalized variants are the
checkpoint's; threshold=calibrated runs that ensembler on VALIDATION seeds first, fits the
Calibrator to its own MADs, writes --out/ensembler_<tag>.json and the export line that deploys it).
Every episode is appended to --out/episodes.jsonl as its batch completes (evaluation/evidence.py:
kill -9 at any time, rerun the same command, finished batches are kept, the rest redone). Then
--out/report.md, --out/pareto.png, --out/summary.json are re-made from that log alone, a
compressed copy written (--out/episodes.jsonl.gz, and --archive PATH.jsonl.gz for the repo), and a
record is appended to benchmarks/results/evidence_<platform>.json (--no-write: not).
`--report --log PATH.jsonl.gz --out DIR` re-makes every table from a compressed log alone.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform as py_platform
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from evla_jax.actions.names import NAMES, PAPER_NAMES  # noqa: E402  (no jax import)

TABLES = ("iv", "iii", "thresholds", "quality")
OOD = ("ood_tasks", "ood_environments", "static_distractors", "dynamic_distractors")


def _floats(s):
    return [float(x) for x in s.split(",") if x]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="RUN_DIR[:STEP]: the policy of Tables IV / III / thresholds "
                                        "(default step: the latest)")
    p.add_argument("--policy", choices=["vla", "zero", "expert"], default="vla",
                   help="vla: --checkpoint; zero / expert: the test policies (harness checks, no checkpoint)")
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--backend", choices=["cpu", "mjx"], default="cpu",
                   help="cpu: MuJoCo C envs, the policy batched on the device (no per-task compile); mjx: "
                        "one jitted scan per task (compiles once per task and layout)")
    p.add_argument("--batching", choices=["shared", "per_cell"], default=None,
                   help="Table IV: all cells in one batch (one compile) or one batch per cell (wall time "
                        "per cell); default per_cell on cpu, shared on gpu")
    p.add_argument("--tables", default="iv,iii,thresholds,quality")
    p.add_argument("--ensemblers", default=",".join(PAPER_NAMES),
                   help="Table IV's cells, name[:key=value...] each (default: the six of the paper; AdaHorizon is "
                        "the reference); any of " + ", ".join(NAMES) + "; threshold=calibrated fits an "
                        "adahorizon_norm's thresholds on validation episodes first (benchmarks/adahorizon_variants.py)")
    p.add_argument("--tasks", default=None, help="comma-separated task names (default: the run's trained tasks)")
    p.add_argument("--episodes_per_task", type=int, default=None,
                   help="Table IV (and quality) episodes per task and cell (default: >= --iv_min / tasks)")
    p.add_argument("--iii_episodes_per_task", type=int, default=None)
    p.add_argument("--iii_ensemblers", default="adahorizon",
                   help="Table III's ensemblers (AdaHorizon, the paper's, by default; e.g. adahorizon,cont adds "
                        "the continuous chunk on the same episodes, paired with AdaHorizon)")
    p.add_argument("--thr_episodes_per_task", type=int, default=None)
    p.add_argument("--calib_episodes_per_task", type=int, default=None)
    p.add_argument("--quality_episodes_per_task", type=int, default=None)
    p.add_argument("--iv_min", type=int, default=500, help="episodes per cell Table IV aims at")
    p.add_argument("--iii_min", type=int, default=200)
    p.add_argument("--thr_min", type=int, default=100)
    p.add_argument("--calib_min", type=int, default=48)
    p.add_argument("--quality_min", type=int, default=200)
    p.add_argument("--num_envs", type=int, default=None, help="envs per batch (default: 12 on cpu, 192 on gpu)")
    p.add_argument("--grid_thresholds", default="0.015,0.03,0.06")
    p.add_argument("--grid_replans", default="0.03,0.06,0.12")
    p.add_argument("--grid_min_actions", default="2,4")
    p.add_argument("--grid_ensembler", default="adahorizon",
                   help="the grid's ensembler: adahorizon (the paper's, raw units) or e.g. adahorizon_norm[:source=cont] "
                        "(normalized units: give --grid_thresholds / --grid_replans on that scale, e.g. 0.1,0.3,1)")
    p.add_argument("--quality_steps", default="auto",
                   help="'auto' (the run's first and middle saved steps before the final), 'none', or S1,S2")
    p.add_argument("--seed", type=int, default=None, help="override the evaluation seed stream's start")
    p.add_argument("--max_steps", type=int, default=0, help="cap every episode (rehearsals, tests)")
    p.add_argument("--out", required=True)
    p.add_argument("--budget", default="", help="per-stage seconds, e.g. iv=600,iii=300,thresholds=300,quality=200")
    p.add_argument("--time_budget_s", type=float, default=0.0, help="the whole run's seconds (0: no limit)")
    p.add_argument("--seed_from", default=None,
                   help="a folder of an earlier (partial) run, copied into --out when --out has no log yet "
                        "(a GPU call resumes what the previous call brought back)")
    p.add_argument("--jax_cache", default=None,
                   help="a folder for JAX's persistent compilation cache (a resumed run skips the compiles)")
    p.add_argument("--report", action="store_true",
                   help="only re-make the report from the episode log (--log, else --out/episodes.jsonl[.gz])")
    p.add_argument("--log", default=None, help="--report: an episode log (.jsonl.gz) to re-make the tables from alone")
    p.add_argument("--archive", default=None,
                   help="also write the compressed episode log here (e.g. benchmarks/results/evidence_iv40_cpu.jsonl.gz)")
    p.add_argument("--no-write", action="store_true", help="append no record to benchmarks/results/")
    a = p.parse_args(argv)
    a.tables = [t for t in a.tables.split(",") if t]
    a.ensemblers = [e for e in a.ensemblers.split(",") if e]
    if "adahorizon" not in a.ensemblers:  # the plain cell: the paper's, the reference
        p.error("--ensemblers must include adahorizon (the reference of the paired tests)")
    bad = [t for t in a.tables if t not in TABLES]
    if bad:
        p.error(f"--tables {bad}: use some of {','.join(TABLES)}")
    gpu = a.platform == "gpu"
    a.batching = a.batching or ("shared" if gpu else "per_cell")
    a.num_envs = a.num_envs or (192 if gpu else 12)
    try:
        a.budget = {k: float(v) for k, v in (kv.split("=") for kv in a.budget.split(",") if kv)}
    except ValueError:
        p.error(f"--budget {a.budget!r}: write stage=seconds pairs, e.g. iv=600,iii=300")
    if set(a.budget) - set(TABLES):
        p.error(f"--budget names {sorted(set(a.budget) - set(TABLES))}: stages are {','.join(TABLES)}")
    if not a.report and a.policy == "vla" and not a.checkpoint:
        p.error("--checkpoint RUN_DIR[:STEP] is needed (or --policy zero|expert, or --report)")
    return a


def split_checkpoint(spec: str):
    run, _, step = spec.rpartition(":")
    return (run, int(step)) if run and step.isdigit() else (spec, None)


def run_info(run: str, step):
    """(step, config) of a checkpoint, from its JSON items only (no weights read)."""
    import ml_collections

    from evla_jax.checkpoints import Checkpointer, checkpoint_dir

    ck = Checkpointer(checkpoint_dir(run), async_save=False)
    try:
        steps = sorted(ck.all_steps())
        step = ck._resolve(step)
        cfg = ml_collections.ConfigDict(ck.restore_metadata(step)["config"])
    finally:
        ck.close()
    return step, cfg, steps


def _iii_ensemblers(spec: str) -> list[str]:
    """--iii_ensemblers as names, AdaHorizon first; an unknown name is an error naming the known ones."""
    names = [x.strip() for x in spec.split(",") if x.strip()]
    bad = [n for n in names if n.split(":")[0] not in NAMES]  # name[:key=value...]
    if not names or bad:
        raise SystemExit(f"--iii_ensemblers {spec!r}: {'unknown ' + ', '.join(bad) if bad else 'empty'}; "
                         f"use names of {', '.join(NAMES)}")
    return sorted(dict.fromkeys(names), key=lambda n: n != "adahorizon")


def _per_task(explicit, target, n_tasks):
    return explicit if explicit else max(1, math.ceil(target / n_tasks))


def _write_json(path, obj):
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".evidence_", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, default=str)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600
    os.replace(tmp, path)


def _check_plan(meta, key, sig):
    old = meta.setdefault("plans", {}).get(key)
    diff = {k: (old.get(k), v) for k, v in sig.items() if k != "rounds" and old.get(k) != v} if old else {}
    if diff:
        raise SystemExit(f"{key}: this --out was started with other settings {diff} (was, now); rerun with the "
                         f"same flags to resume (more episodes are fine), or use a new --out")
    meta["plans"][key] = sig


def main(argv=None):
    a = parse_args(argv)
    if a.platform == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.makedirs(a.out, exist_ok=True)
    if a.seed_from and not os.path.exists(os.path.join(a.out, "episodes.jsonl")):
        import shutil

        for name in ("episodes.jsonl", "meta.json"):
            if os.path.exists(os.path.join(a.seed_from, name)):
                shutil.copyfile(os.path.join(a.seed_from, name), os.path.join(a.out, name))
    meta_path = os.path.join(a.out, "meta.json")
    meta = json.load(open(meta_path)) if os.path.exists(meta_path) else {"runs": []}
    if a.report:
        return report(a, meta)
    import jax

    if a.jax_cache:
        jax.config.update("jax_compilation_cache_dir", a.jax_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from benchmarks import adahorizon_variants as AV
    from evla_jax.evaluation import evidence as ev
    from evla_jax.evaluation import policy as P
    from evla_jax.recipes import pipeline

    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", str(dev))
    t_start = time.monotonic()
    deadline = t_start + a.time_budget_s if a.time_budget_s else None
    say = lambda s: print(s, flush=True)  # noqa: E731
    # ---- the policy, its seeds and tasks
    if a.policy == "vla":
        run, step = split_checkpoint(a.checkpoint)
        step, cfg, steps = run_info(run, step)
        final = f"step_{step}"
        seed0 = pipeline.eval_seed(cfg) if a.seed is None else a.seed
        val0 = pipeline.val_seed(cfg)
        trained = pipeline.eval_tasks(cfg)
        policies = {final: lambda s=step: P.load_policy(run, step=s)}
    else:
        run, steps, final = None, [], a.policy
        seed0 = 200_007 if a.seed is None else a.seed
        val0, trained = seed0 - 100_000, None
        policies = {final: (P.ZeroPolicy if a.policy == "zero" else P.ExpertPolicy)}
    tasks = [t for t in a.tasks.split(",") if t] if a.tasks else trained
    ind = ev.suite_task_names("in_distribution", tasks)
    quality = []
    if "quality" in a.tables and run is not None and a.quality_steps != "none":
        earlier = [s for s in steps if s < step]
        qs = ([earlier[0], earlier[len(earlier) // 2]] if len(earlier) > 2 else earlier) if a.quality_steps == "auto" \
            else [int(x) for x in a.quality_steps.split(",")]
        quality = sorted(set(qs) - {step})
        for s in quality:
            if s not in steps:
                raise SystemExit(f"--quality_steps {s}: not a saved step of {run} (steps there: {steps})")
            policies[f"step_{s}"] = lambda s=s: P.load_policy(run, step=s)
    log = ev.EpisodeLog(a.out)
    if log.dropped:
        say(f"resume: dropped {log.dropped} lines of unfinished batches (torn or partial); they are redone")
    say(f"evidence: policy {final} ({run or a.policy}), {card}, backend {a.backend}, batching {a.batching}, "
        f"tasks {ind}, evaluation seeds from {seed0}, {len(log.done)} batches already done")
    shared = a.batching == "shared"
    mk = lambda e: ev.sweep.make_cells(list(e))  # noqa: E731
    n_before = sum(len(v) for v in log.done.values())
    # this run's entry, written now and completed at the end (a killed run stays "complete": null)
    command = " ".join(["benchmarks/evidence.py"] + list(sys.argv[1:] if argv is None else argv))
    this_run = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "command": command,
                "card": card, "host": py_platform.node(), "cpus": os.cpu_count(), "jax": jax.__version__,
                "checkpoint": a.checkpoint, "policy": a.policy, "backend": a.backend, "batching": a.batching,
                "seed0": seed0, "val_seed0": val0, "tasks": ind, "seconds": None, "cpu_s": None,
                "episodes_run": None, "complete": None}
    meta["runs"].append(this_run)
    meta["final"] = final
    _write_json(meta_path, meta)

    spent = dict.fromkeys(TABLES, 0.0)

    def get_policy(ckpt):
        if ckpt not in loaded:
            loaded[ckpt] = policies[ckpt]()
        return loaded[ckpt]

    def promptable(ckpt, suite, names):
        """The tasks of `names` whose instruction the policy takes; the others are left out, loudly."""
        bad = ev.unpromptable(get_policy(ckpt), suite, names)
        for t, why in bad.items():
            say(f"  SKIPPED {suite}/{t}: {why}")
            meta.setdefault("skipped", {})[f"{ckpt}|{suite}/{t}"] = why
        return [t for t in names if t not in bad]

    def stage(name, ckpt, units, key):
        """Run the units of one stage not in the log yet, under what is left of --budget[key]."""
        if not units:
            return True
        sig = {"per_cell": units[0].per_cell, "seed0": units[0].seed,
               "tasks": sorted({u.suite + "/" + u.task for u in units}),
               "cells": sorted({c.label for u in units for c in u.cells}), "max_steps": a.max_steps,
               "backend": a.backend, "rounds": max(u.round for u in units) + 1}
        _check_plan(meta, f"{name}|{ckpt}|{units[0].suite}", sig)
        _write_json(meta_path, meta)
        done = sum(u.uid in log.done for u in units)
        say(f"[{name} {ckpt} {units[0].suite}] {len(units)} batches ({done} done), {units[0].per_cell} episodes "
            f"per cell in each")
        if done == len(units):
            return True
        left = a.budget[key] - spent[key] if key in a.budget else None
        if left is not None and left <= 0:
            say(f"  budget of {key} spent: {len(units) - done} batches left (rerun to resume)")
            return False
        t0 = time.monotonic()
        r = ev.run_units(get_policy(ckpt), units, log, backend=a.backend, max_steps=a.max_steps or None, budget_s=left,
                         deadline=deadline, say=say)
        spent[key] += time.monotonic() - t0
        return r["left"] == 0

    loaded, complete = {}, {}
    # Table IV's cells by name with options (adahorizon_variants.py): statistics filled from the
    # policy; threshold=calibrated fitted first on validation seeds with that ensembler's own MADs
    stats = None
    if AV.needs_stats(AV.parse(",".join(a.ensemblers)) + AV.parse(",".join(_iii_ensemblers(a.iii_ensemblers)))
                      + AV.parse(a.grid_ensembler)):
        st = getattr(get_policy(final), "statistics", None)
        stats = None if st is None else (st.action.q01, st.action.q99)
    calibrated = {}  # AV.short(base) -> the calibrated spec

    def calibrate(sp):
        """The spec with thresholds fitted on validation episodes of its own ensembler (None: not yet)."""
        base = AV.calibration_spec(sp)
        if AV.short(base) in calibrated:
            return calibrated[AV.short(base)]
        units = ev.plan("calibrate", final, "in_distribution", tasks, mk([base]),
                        _per_task(a.calib_episodes_per_task, a.calib_min, len(ind)), a.num_envs, val0, True)
        if not stage(f"calibrate+{AV.short(base)}", final, units, "iv"):
            return None
        cal_recs = [r for u in units for r in log.done[u.uid]]
        pick, rule = ev.calibrated_pick(cal_recs), "successful validation episodes"
        if pick is None:  # no validation success (a weak or random policy): said, then fitted on all of them
            pick, rule = ev.calibrated_pick(cal_recs, include_failures=True), "ALL validation episodes (none succeeded)"
        from evla_jax.actions import calibrate as calib_lib

        out = calibrated[AV.short(base)] = calib_lib.calibrated_config(base, pick)
        path = AV.save(a.out, out, {"checkpoint": final, "validation_seed0": val0, "tasks": ind, "fitted_on": rule,
                                    "episodes": sum(u.size for u in units), "percentiles": [75, 90], "pick": list(pick)})
        meta.setdefault("calibrated_cells", {})[AV.short(base)] = {"pick": list(pick), "file": path, "rule": rule,
                                                                 "export": AV.export_command(run, out)}
        say(f"[calibrate {base['name']}] pick {pick} from {rule} -> {path}\n  deploy: {AV.export_command(run, out)}")
        return out

    def cells_of(text):
        """[spec] of a comma list, statistics filled, calibrations run (None where one is unfinished)."""
        out = [AV.resolve(sp, stats) for sp in AV.parse(text)]
        return [calibrate(sp) if AV.is_calibrated(sp) else sp for sp in out]

    iv_specs = cells_of(",".join(a.ensemblers))
    iv_ready = all(sp is not None for sp in iv_specs)
    q_specs = [AV.resolve(sp, stats) for sp in AV.parse(",".join(a.ensemblers)) if not AV.is_calibrated(sp)]
    if "iv" in a.tables:
        if iv_ready:
            units = ev.plan("iv", final, "in_distribution", tasks, mk(iv_specs),
                            _per_task(a.episodes_per_task, a.iv_min, len(ind)), a.num_envs, seed0, shared)
            complete["iv"] = stage("iv", final, units, "iv")
        else:
            say("  [iv] waits for its calibration batches (rerun to resume)")
            complete["iv"] = False
    if "iii" in a.tables:
        ok = True
        # one plan per ensembler (AdaHorizon's units, and a log resumed from an AdaHorizon-only run,
        # stay valid when another is added); the same seeds, so the ensemblers pair episode by episode
        suites = OOD if "iv" in a.tables else ("in_distribution",) + OOD
        names = {suite: promptable(final, suite, ev.suite_task_names(suite, tasks)) for suite in suites}
        for ens in _iii_ensemblers(a.iii_ensemblers):
            (spec,) = cells_of(ens)
            if spec is None:
                ok = False
                continue
            for suite in suites:
                units = ev.plan("iii", final, suite, names[suite], mk([spec]),
                                _per_task(a.iii_episodes_per_task, a.iii_min, len(names[suite])), a.num_envs,
                                seed0, True) if names[suite] else []
                ok = stage("iii" if ens == "adahorizon" else f"iii+{AV.short(spec)}", final, units, "iii") and ok
        complete["iii"] = ok
    if "thresholds" in a.tables:
        (gspec,) = [AV.resolve(sp, stats if sp["name"] != "adahorizon" else None) for sp in AV.parse(a.grid_ensembler)]
        cal = ev.plan("calibrate", final, "in_distribution", tasks, mk([gspec]),
                      _per_task(a.calib_episodes_per_task, a.calib_min, len(ind)), a.num_envs, val0, True)
        ok = stage("calibrate" if gspec == {"name": "adahorizon"} else f"calibrate+{AV.short(gspec)}", final, cal,
                   "thresholds")
        if ok:
            pick = ev.calibrated_pick([r for u in cal for r in log.done[u.uid]])
            meta["calibrated"] = pick
            say(f"[calibrate] the Calibrator's pick (75th / 90th percentile of the MADs of successful "
                f"validation episodes): {pick}")
            cells = ev.grid_cells(_floats(a.grid_thresholds), _floats(a.grid_replans),
                                  [int(x) for x in _floats(a.grid_min_actions)], pick, gspec)
            units = ev.plan("thresholds", final, "in_distribution", tasks, cells,
                            _per_task(a.thr_episodes_per_task, a.thr_min, len(ind)), a.num_envs, seed0, True)
            ok = stage("thresholds", final, units, "thresholds")
        complete["thresholds"] = ok
    if quality:
        ok = True
        for s in quality:
            units = ev.plan("iv", f"step_{s}", "in_distribution", tasks, mk(q_specs),
                            _per_task(a.quality_episodes_per_task, a.quality_min, len(ind)), a.num_envs, seed0, shared)
            ok = stage("iv", f"step_{s}", units, "quality") and ok
        complete["quality"] = ok
    seconds = time.monotonic() - t_start
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = ru.ru_utime + ru.ru_stime  # this process's CPU time: on a shared box, wall time is others' too
    n_new = sum(len(v) for v in log.done.values()) - n_before
    this_run.update(seconds=round(seconds, 1), cpu_s=round(cpu_s, 1), episodes_run=n_new, complete=complete)
    _write_json(meta_path, meta)
    rep = report(a, meta)
    keep = ("date", "command", "card", "host", "cpus", "jax", "seconds", "cpu_s", "episodes_run", "complete")
    rec = {k: this_run[k] for k in keep}
    rec.update(out=os.path.abspath(a.out), episodes_per_s=round(n_new / max(seconds, 1e-9), 3))
    say(f"ran {n_new} episodes in {seconds:.0f} s wall, {cpu_s:.0f} s CPU ({rec['episodes_per_s']} episodes/s); "
        f"complete: {complete}")
    if not a.no_write:
        path = os.path.join(ROOT, "benchmarks", "results", f"evidence_{a.platform}.json")
        hist = json.load(open(path)) if os.path.exists(path) else []
        _write_json(path, hist + [rec])
    return rep


def report(a, meta):
    from evla_jax.evaluation import evidence, evidence_report

    recs = evidence.read_records(a.log or a.out)
    if not a.log and os.path.exists(os.path.join(a.out, "episodes.jsonl")):  # the compressed copy (what lands in
        evidence.write_compressed(recs, os.path.join(a.out, "episodes.jsonl.gz"))  # the repo), the same records
    if a.archive:
        evidence.write_compressed(recs, a.archive)
    runs = meta.get("runs", [])
    info = {}
    if runs:
        last = runs[-1]
        info = {"checkpoint": last.get("checkpoint") or last.get("policy"),
                "evaluation seeds": f"{last['seed0']} + round",
                "Calibrator seeds (validation)": f"{last['val_seed0']} + round", "tasks": ", ".join(last["tasks"]),
                "backend / batching": f"{last['backend']} / {last['batching']}",
                "runs": "; ".join(f"{r['date']} {r['card']} " + (
                    f"{r['seconds']} s wall, {r.get('cpu_s')} s CPU, {r['episodes_run']} episodes"
                    if r.get("seconds") is not None else "(did not finish)") for r in runs),
                "Calibrator's pick (threshold, replan; min_actions 4)": meta.get("calibrated", "not run")
                if meta.get("calibrated", "not run") is not None else "none (no validation episode succeeded)",
                "calibrated cells (fitted on validation seeds; deploy with)": "; ".join(
                    f"{v['pick']}: {v['export']}" for v in meta.get("calibrated_cells", {}).values()) or "none",
                "tasks left out (the policy cannot take their instruction)":
                    "; ".join(f"{k}: {v}" for k, v in meta.get("skipped", {}).items()) or "none",
                "episodes in the log": len(recs)}
    out = evidence_report.make_report(recs, a.out, meta.get("final"), info)
    summary = {k: v for k, v in out.items() if k != "markdown"}
    _write_json(os.path.join(a.out, "summary.json"), summary)
    print(out["markdown"])
    return out


if __name__ == "__main__":
    main()
