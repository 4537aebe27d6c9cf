"""The `:gpu` recipe end to end in one process, every stage under its own budget (issue 41):

  collect  the scripted expert on MJX (sim.collect.collect_mjx: batches of --collect_envs envs
           mixing every task of the suite, ONE compiled program) into memory
  train    configs/sim.py:<variant> on those episodes (data.source=memory, data.device_resident:
           every frame on the device once, each batch drawn inside the train step, data/device.py),
           stopped by --train_s
  eval     --eval_suites (suite:episodes per task) on MJX through the ONE rollout program
           (evaluation.rollout.run_batch_mjx), in equal batches of --eval_batch envs mixing tasks
           and suites (task specs per env), on the evaluation seeds (config.eval.seed; --eval_stream
           val: the validation seeds), episode keys as the evaluator's (rollout.episode_keys)
  flops    the train step's steps/s (median after warm-up), its matmul FLOPs
           (benchmarks/train_step.forward_flops, 3F per step) and the fraction of the bf16 peak
  probe    does the trained policy read its image (evaluation/image_probe.py, on the MuJoCo C twin,
           validation seeds): per --probe_tasks task, the first chunk against the expert's across
           layouts (R^2) and the chunk's change when the images, or the proprio, are rolled across
           envs mid-approach; tasks until --probe_s is spent

  python benchmarks/gpu_recipe.py --platform gpu --out $OUT/recipe.json           # the GPU run (<= 9 min)
  python benchmarks/gpu_recipe.py --quick --out /tmp/recipe.json                  # CPU rehearsal (< 3 min):
      the debug model, two tasks, MuJoCo C collection and evaluation (MJX compiles for minutes on XLA CPU)

The summary JSON is rewritten after every stage; the last lines printed are a table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", required=True)
    p.add_argument("--work", default="/tmp/evla_gpu_recipe")
    p.add_argument("--variant", default=None, help="configs/sim.py variant (gpu; quick: debug)")
    p.add_argument("--tasks", default="", help="task names of the suite (default: all)")
    p.add_argument("--backend", choices=["mjx", "cpu"], default=None, help="collect + eval (gpu: mjx)")
    p.add_argument("--collect_s", type=float, default=None)
    p.add_argument("--collect_envs", type=int, default=None)
    p.add_argument("--collect_episodes", type=int, default=None, help="attempts per task")
    p.add_argument("--train_s", type=float, default=None)
    p.add_argument("--train_steps", type=int, default=None)
    p.add_argument("--eval_s", type=float, default=None)
    p.add_argument("--eval_suites", default=None,
                   help="suite:episodes_per_task,... in the one eval batch (default ood_env:20,ood_tasks:60,real:40, in batches of --eval_batch; "
                        "quick: real:2,ood_env:1)")
    p.add_argument("--eval_batch", type=int, default=240, help="envs per eval batch (one program for all)")
    p.add_argument("--probe_s", type=float, default=None, help="the image probe's budget (0: skip it)")
    p.add_argument("--probe_tasks", default="pick_block_away,pick_ball_left,pick_rock_right,stack_block_on_block2")
    p.add_argument("--probe_envs", type=int, default=None, help="layouts per probed task")
    p.add_argument("--eval_stream", choices=["eval", "val"], default="eval",
                   help="eval: the final evaluation seeds (config.eval.seed); val: the validation seeds (choose recipes there)")
    p.add_argument("--seed", type=int, default=7)
    a = p.parse_args(argv)
    q = a.quick
    d = lambda v, quick, full: v if v is not None else (quick if q else full)  # noqa: E731
    a.variant = d(a.variant, "debug", "gpu")
    a.tasks = a.tasks or ("pick_block_away,open_drawer" if q else "")
    a.collect_s, a.collect_envs = d(a.collect_s, 60, 110), d(a.collect_envs, 4, 1024)
    a.collect_episodes = d(a.collect_episodes, 2, 200)
    a.train_s, a.train_steps = d(a.train_s, 40, 200), d(a.train_steps, 4, 6000)
    a.eval_s = d(a.eval_s, 40, 200)
    a.probe_s = d(a.probe_s, 60, 45)
    a.probe_envs = d(a.probe_envs, 4, 16)
    a.eval_suites = d(a.eval_suites, "real:2,ood_env:1", "ood_env:20,ood_tasks:60,real:40")
    return a


def main(argv=None):
    a = parse_args(argv)
    for mod in ("tensorflow", "tensorflow_datasets"):  # absent on the GPU image: fail here alike
        sys.modules[mod] = None
    import jax
    import numpy as np

    from benchmarks.budget import BudgetStop, log, write_json
    from evla_jax import jax_cache

    platform = a.platform or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    backend = a.backend or ("mjx" if platform == "gpu" else "cpu")
    cache = jax_cache.enable()
    from configs.sim import get_config
    from evla_jax.actions.registry import get_ensembler
    from evla_jax.data.memory import MemoryDataset
    from evla_jax.evaluation import control, policy as eval_policy, report, rollout
    from evla_jax.sim import collect, tasks as sim_tasks
    from evla_jax.recipes import pipeline
    from evla_jax.training import trainer

    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    dev = jax.devices()[0]
    s = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__, "backend": backend,
         "command": " ".join(["benchmarks/gpu_recipe.py"] + sys.argv[1:]), "cache_dir": cache,
         "date": time.strftime("%Y-%m-%d %H:%M:%S"), "stages": {}}
    t_all = time.monotonic()
    config = get_config(a.variant)
    config.workdir = os.path.join(a.work, "run")
    config.data.source, config.eval.enabled, config.seed = "memory", False, a.seed
    config.collect.val_episodes, config.train.eval_every = 0, 0  # no held-out collection inside training
    mcfg = trainer.model_config_from(config)
    # the training tasks as the pipeline collects them (config.collect.appearance: the `:gpu` recipe
    # collects half of its episodes under the training looks, ranges disjoint from ood_env's)
    tasks = [t for t in pipeline._collect_tasks(config) if not a.tasks or t.name in a.tasks.split(",")]
    name = pipeline._dataset_names(config)[0][0]
    ds = MemoryDataset(name, image_size=mcfg.image_size, wrist=bool(config.collect.get("wrist", False)))
    counter = jax_cache.CompileCounter().start()

    def finish(stage, t0, **info):
        s["stages"][stage] = dict(wall_s=round(time.monotonic() - t0, 1), compiles=counter.compiles,
                                  cache_hits=counter.hits, compile_s=round(counter.seconds, 1), **info)
        counter.events = counter.hits = 0
        counter.seconds = 0.0
        s["total_s"] = round(time.monotonic() - t_all, 1)
        write_json(a.out, s)
        log(f"stage {stage}: {s['stages'][stage]}"[:600])

    # ---- collect
    t0 = time.monotonic()
    if backend == "mjx":
        rep = collect.collect_mjx(tasks, a.collect_episodes, ds, image_size=mcfg.image_size, num_envs=a.collect_envs,
                                  seed=a.seed, budget_s=a.collect_s, log=log)
    else:
        rep = collect.collect(tasks, a.collect_episodes, ds, image_size=mcfg.image_size, num_envs=a.collect_envs,
                              seed=a.seed, order="round", budget_s=a.collect_s, progress=False)
    finish("collect", t0, episodes=ds.num_episodes, frames=ds.num_steps, per_task=rep["tasks"],
           batches=rep.get("batches"), budget_s=a.collect_s)
    if ds.num_episodes == 0:
        raise SystemExit("no successful expert episode: nothing to train on")
    # ---- train
    t0 = time.monotonic()
    shutil.rmtree(config.workdir, ignore_errors=True)
    steps = a.train_steps
    config.train.steps = config.optim.total_steps = config.train.save_every = steps
    config.optim.warmup_steps = min(int(config.optim.warmup_steps), steps // 10)
    config.train.log_every = min(25, steps)
    config.data.shuffle_buffer = max(int(config.data.shuffle_buffer), ds.num_steps)
    config.data.device_resident = True  # every frame on the device, batches drawn in the step (data/device.py)
    with BudgetStop(a.train_s - 5) as stop:
        out = pipeline.train_from_config(config, log=log, memory={ds.name: ds}, progress=False)
    hist = out["train"]["history"]
    bs = int(config.train.batch_size)
    rates = [h["samples_per_s"] for h in hist if "samples_per_s" in h]
    sps = float(np.median(rates[1:] or rates or [0.0])) / bs
    losses = [h["loss"] for h in hist if "loss" in h] or [None]
    finish("train", t0, steps_done=int(out["train"]["state"].step), steps_planned=steps, budget_stop=stop.sent > 0,
           batch_size=bs, steps_per_s=round(sps, 2), model=mcfg.name, loss_first=losses[0], loss_last=losses[-1],
           budget_s=a.train_s)
    # ---- flops
    t0 = time.monotonic()
    try:
        from benchmarks import train_step as TS

        f = TS.forward_flops(mcfg, bs)
        tf = 3 * f * sps
        finish("flops", t0, forward_tflop=f / 1e12, train_tflops_per_s=tf / 1e12,
               frac_bf16_datasheet=tf / TS.PEAK_DATASHEET, frac_bf16_measured=tf / TS.PEAK_MEASURED,
               note="3F per step (forward + both backward matmuls); peaks of an H100 (train_step.py)")
    except Exception as e:  # the figure is optional; the evaluation still runs
        finish("flops", t0, error=f"{type(e).__name__}: {e}"[:300])
    # ---- eval: one batch mixing every task of every suite, through the one program, on the
    # evaluation stream (seeds disjoint from collection's config.seed and validation's)
    t0 = time.monotonic()
    policy = eval_policy.load_policy(config.workdir)
    seed = pipeline.eval_seed(config) if a.eval_stream == "eval" else pipeline.val_seed(config)
    mix, keys, rows = [], [], []  # rows: (suite, task name) per env
    for item in a.eval_suites.split(","):
        sname, per = item.split(":")
        names = [t.name for t in sim_tasks.suite(sname)]
        for ti, t in enumerate(sim_tasks.suite(sname)):
            if a.tasks and t.name not in a.tasks.split(","):  # --tasks filters every suite
                continue
            mix += [t] * int(per)
            keys.append(rollout.episode_keys(seed, sname, names.index(t.name), list(range(int(per)))))
            rows += [(sname, t.name)] * int(per)
    keys = jax.numpy.concatenate(keys)
    uniq = list(dict.fromkeys((r, t.instruction) for r, t in zip(rows, mix)))
    policy.bind([ins for _, ins in uniq])
    idx = np.asarray([uniq.index((r, t.instruction)) for r, t in zip(rows, mix)], np.int32)
    n = len(mix)
    ens = str(config.eval.get("ensembler", "ar") or "ar")
    success, done = np.zeros(n, bool), np.zeros(n, bool)
    B = min(n, a.eval_batch)  # every batch the same N: one compiled program for every suite

    suite_of, task_of = np.asarray([r[0] for r in rows]), np.asarray([r[1] for r in rows])

    def summarize():
        suites = {}
        for sname in dict.fromkeys(suite_of):
            m = (suite_of == sname) & done
            if not m.any():
                continue
            k_s, n_s = int(success[m].sum()), int(m.sum())
            per_task = {}
            for t in dict.fromkeys(task_of[suite_of == sname]):
                mt = m & (task_of == t)
                per_task[str(t)] = f"{int(success[mt].sum())}/{int(mt.sum())}"
            suites[str(sname)] = dict(episodes=n_s, successes=k_s, success_rate=k_s / n_s,
                                 ci95=report.wilson(k_s, n_s), per_task=per_task)
        return suites

    for lo in range(0, n, B):
        sel = np.arange(lo, lo + B) % n  # the last batch is padded with repeats (not counted twice)
        if backend == "mjx":
            g = [control.Group(get_ensembler(ens), B)]
            res = rollout.run_batch_mjx(policy, g, [mix[i] for i in sel], idx[sel], keys[sel],
                                        render_size=policy.image_size or 64)
            new = np.asarray(res.success)
        else:  # MuJoCo C runs one task per batch
            new = np.zeros(B, bool)
            for u in np.unique(idx[sel]):
                m = idx[sel] == u
                g = [control.Group(get_ensembler(ens), int(m.sum()))]
                r = rollout.run_batch_cpu(policy, g, mix[int(sel[m][0])], int(u), keys[sel[m]],
                                          render_size=policy.image_size or 64)
                new[m] = r.success
        first = ~done[sel] & (np.arange(B) < n - lo)
        success[sel[first]], done[sel[first]] = new[first], True
        suites = summarize()
        k, m_done = int(success[done].sum()), int(done.sum())
        # the record after every batch (a budget cut keeps what was done); counters not reset
        s["stages"]["eval"] = dict(wall_s=round(time.monotonic() - t0, 1), compiles=counter.compiles,
                                   cache_hits=counter.hits, compile_s=round(counter.seconds, 1),
                                   episodes=m_done, planned=n, successes=k, success_rate=k / m_done,
                                   ci95=report.wilson(k, m_done), suites=suites, ensembler=ens,
                                   seed_stream=a.eval_stream, seed=seed, batch=B,
                                   program_compiles=counter.compiles_of("_rollout_program"), budget_s=a.eval_s)
        s["total_s"] = round(time.monotonic() - t_all, 1)
        write_json(a.out, s)
        log(f"eval {m_done}/{n} episodes: {k} successes; " + "; ".join(
            f"{x}: {r['successes']}/{r['episodes']}" for x, r in suites.items()))
    for sname, r in suites.items():
        log(f"eval {sname}: {r['successes']}/{r['episodes']} = {100 * r['success_rate']:.1f}% "
            f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]  {r['per_task']}")
    # ---- probe: does it read its image (the validation stream's layouts, never the evaluation's)
    t0 = time.monotonic()
    if a.probe_s > 0:
        from evla_jax.evaluation import image_probe

        rows_p = {}
        pseed = pipeline.val_seed(config)
        for name_ in [x for x in a.probe_tasks.split(",") if x]:
            if time.monotonic() - t0 > a.probe_s or (a.tasks and name_ not in a.tasks.split(",")):
                continue
            task = sim_tasks.get_task(name_)
            policy.bind([task.instruction])
            r = image_probe.reset_probe(policy, task, a.probe_envs, pseed)
            w = image_probe.swap_probe(policy, task, a.probe_envs, pseed, pre=5)
            rows_p[name_] = {"reset_cont": r["cont"], "expert_std_mm": r["expert_std_mm"], "swap": w}
            log(f"probe {name_}: reset R2 {r['cont']['r2']} | mid-approach image roll {w['image_swap_mm']} mm, "
                f"proprio roll {w['proprio_swap_mm']} mm (chunk {w['cont_mm']} mm)")
        finish("probe", t0, seed=pseed, envs=a.probe_envs, tasks=rows_p, budget_s=a.probe_s)
    counter.stop()
    print("\n========== gpu_recipe ==========")
    print(f"device {s['device']}  backend {backend}  total {s['total_s']} s  cache {cache}")
    for k_, r in s["stages"].items():
        keep = {x: r[x] for x in ("episodes", "frames", "steps_done", "steps_per_s", "frac_bf16_datasheet",
                                  "success_rate", "ci95", "compiles", "cache_hits", "error") if x in r}
        print(f"{k_:8s} {r['wall_s']:7.1f}s  {json.dumps(keep)}")
    print(f"written: {a.out}")


if __name__ == "__main__":
    main()
