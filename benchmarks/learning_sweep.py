"""Which training recipe makes the policy succeed? Variants of a configs/sim.py variant, trained
side by side on the same expert episodes and judged on held-out data only (issue 16).

  python benchmarks/learning_sweep.py --out DIR --base cpu --episodes 48 --val_episodes 3 \
      --variants "base: ; proprio: model.overrides.use_proprio=True ; lr1e-3: optim.lr=1e-3" \
      --total_s 540 [--eval_episodes 4] [--image_size 56]

One process: (1) the scripted expert's episodes into memory, training data from config.seed and
held-out validation episodes from the validation seed stream (recipes.pipeline.val_seed);
(2) for each variant, in order: train from scratch (train_from_config, data.source=memory),
open-loop validation on the held-out episodes (val_l1 against the best constant action), then
closed-loop success in the twin on VALIDATION seeds (never the final evaluation's: recipes are
chosen here, so the evaluation seeds stay untouched). Each variant has the time left divided by
the variants left; results are written after every variant to DIR/learning_sweep.json, and a
table is printed last. Runs on the CPU (tiny sizes, a rehearsal) and on one GPU.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import sys
import time



def parse_variants(text: str) -> list[tuple[str, dict]]:
    """"name: k=v k=v ; name2: ..." -> [(name, {k: v})]; values are Python literals or strings."""
    out = []
    for part in text.split(";"):
        part = part.strip()
        if not part:
            continue
        if ":" not in part:
            raise ValueError(f"variant {part!r}: write 'name: key=value key=value'")
        name, rest = part.split(":", 1)
        kv = {}
        for item in rest.split():
            if "=" not in item:
                raise ValueError(f"variant {name!r}: {item!r} is not key=value")
            k, v = item.split("=", 1)
            try:
                kv[k] = ast.literal_eval(v)
            except (ValueError, SyntaxError):
                kv[k] = v
        out.append((name.strip(), kv))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"variant names repeat: {names}")
    return out


def apply_overrides(config, overrides: dict) -> None:
    for key, value in overrides.items():
        node, parts = config, key.split(".")
        for p in parts[:-1]:
            node = node[p]
        with node.unlocked():
            node[parts[-1]] = value


def per_task_counts(records) -> dict:
    """{task: [successes, episodes]} of an evaluation's episode records."""
    out: dict = {}
    for rec in records:
        d = out.setdefault(rec["task"], [0, 0])
        d[0] += int(rec["success"])
        d[1] += 1
    return out


def write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=str)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--work", default="/tmp/evla_learning_sweep")
    ap.add_argument("--base", default="cpu", help="configs/sim.py variant the variants start from")
    ap.add_argument("--variants", default="base:")
    ap.add_argument("--episodes", type=int, default=0, help="training episodes per task (0: the config's)")
    ap.add_argument("--val_episodes", type=int, default=3)
    ap.add_argument("--eval_episodes", type=int, default=4, help="closed-loop episodes per task, validation seeds")
    ap.add_argument("--eval_num_envs", type=int, default=48)
    ap.add_argument("--tasks", default="", help="task names (default: the config's collect.tasks or the suite)")
    ap.add_argument("--total_s", type=float, default=540)
    ap.add_argument("--collect_s", type=float, default=0, help="0: collect all --episodes")
    ap.add_argument("--num_envs", type=int, default=32, help="expert episodes per collection batch")
    ap.add_argument("--final_eval_episodes", type=int, default=0,
                    help="> 0: also evaluate each variant on the EVALUATION seeds (recipes.pipeline.eval_seed), "
                         "this many episodes per task: the reported figure, never used to choose a variant")
    ap.add_argument("--backend", default="cpu", choices=["cpu", "mjx", "auto"],
                    help="rollout path of the checks and evaluations (cpu: MuJoCo C + the policy on the device; "
                         "mjx compiles once per task, ~90 s each on an H200)")
    ap.add_argument("--copy_curves", action="store_true", help="copy each variant's learning_curve.png to --out")
    ap.add_argument("--eval_suites", default="real",
                    help="suites of the closed-loop check on validation seeds, e.g. real,ood_env,ood_tasks: "
                         "each but ood_tasks runs --eval_tasks (default: the base config's tasks) in its "
                         "conditions; ood_tasks runs its own tasks")
    ap.add_argument("--eval_tasks", default="", help="tasks of the in-distribution-derived suites (default: "
                                                     "the base config's collect.tasks or the suite)")
    ap.add_argument("--blind", action="store_true",
                    help="also the blind control on the 'real' suite (each image from another layout of the task)")
    ap.add_argument("--save_run", default="", help="variant whose run folder (last checkpoint) is tarred to --out")
    a = ap.parse_args(argv)
    t_start = time.monotonic()
    variants = parse_variants(a.variants)
    os.makedirs(a.out, exist_ok=True)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(a.work, "jax_cache"))

    import jax

    from configs import sim as sim_configs
    from evla_jax.data.memory import MemoryDataset
    from evla_jax.sim import collect
    from evla_jax.recipes import pipeline
    from evla_jax.training import aux_object

    results = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
               "date": time.strftime("%Y-%m-%d %H:%M:%S"), "argv": sys.argv[1:], "variants": {}}
    path = os.path.join(a.out, "learning_sweep.json")

    base = sim_configs.get_config(a.base)
    if a.tasks:
        with base.collect.unlocked():
            base.collect.tasks = a.tasks
    base_tasks = [t.name for t in pipeline._collect_tasks(base)]
    eval_tasks = a.eval_tasks.split(",") if a.eval_tasks else base_tasks
    name = base.data.datasets[0][0]
    episodes = a.episodes or int(base.collect.episodes)
    datasets: dict = {}  # the expert's episodes, once per distinct collection (variants may change it)

    def collected(c):
        """(train, val) episodes of config c's collection (its tasks, look, image size), collected once."""
        tasks = pipeline._collect_tasks(c)
        size = int(c.collect.image_size)
        obj = bool(c.collect.get("record_object", False))  # object_pos with every frame (aux loss)
        key = (tuple((t.name, int(t.appearance)) for t in tasks), size, bool(c.collect.get("wrist", False)), obj)
        if key in datasets:
            return datasets[key]
        t0 = time.monotonic()
        wrist = bool(c.collect.get("wrist", False))
        train = MemoryDataset(name, image_size=size, wrist=wrist)
        rep = collect.collect(tasks, episodes, train, image_size=size, num_envs=min(a.num_envs, episodes),
                              wrist=wrist, seed=int(c.seed), order="round" if a.collect_s else "task",
                              budget_s=a.collect_s or None, nthread=os.cpu_count(), progress=False,
                              parallel_compile=True, log=print, record_object=obj)
        val = MemoryDataset(name, image_size=size, wrist=wrist)
        collect.collect(tasks, a.val_episodes, val, image_size=size, num_envs=min(a.num_envs, episodes),
                        wrist=wrist, seed=pipeline.val_seed(c), nthread=os.cpu_count(), progress=False,
                        pad_batches=True, record_object=obj)
        info = {"seconds": round(time.monotonic() - t0, 1), "train_episodes": train.num_episodes,
                "train_steps": train.num_steps, "val_episodes": val.num_episodes, "key": str(key),
                "expert": {k: v["rate"] for k, v in rep["tasks"].items()}}
        results.setdefault("collect", []).append(info)
        print(f"collected {train.num_episodes} training episodes ({train.num_steps} frames) and "
              f"{val.num_episodes} validation episodes in {info['seconds']} s ({len(tasks)} tasks, look "
              f"{sorted({int(t.appearance) for t in tasks})})", flush=True)
        write_json(path, results)
        datasets[key] = (train, val)
        return datasets[key]

    for i, (vname, overrides) in enumerate(variants):
        left = a.total_s - (time.monotonic() - t_start) - 10
        share = left / (len(variants) - i)
        if share < 20:
            results["variants"][vname] = {"skipped": f"{left:.0f}s left"}
            continue
        c = sim_configs.get_config(a.base)
        c.workdir = os.path.join(a.work, vname)
        c.data.source = "memory"
        c.eval.enabled = False
        c.eval.backend = a.backend
        if a.tasks:
            with c.collect.unlocked():
                c.collect.tasks = a.tasks
        apply_overrides(c, overrides)
        aux_object.resolve(c)  # train.aux_object_weight > 0: the object head and collect.record_object
        row = {"overrides": overrides}
        try:
            train, val = collected(c)
            t0 = time.monotonic()
            out = pipeline.train_from_config(c, memory={name: train, "__val__": val}, progress=False,
                                             log=lambda m: print(f"[{vname}] {m}", flush=True))
            hist = out["train"]["history"]
            tr = [r for r in hist if r.get("kind", "train") == "train"]
            vals = [r for r in hist if r.get("kind") == "val"]
            row["train_s"] = round(time.monotonic() - t0, 1)
            row["final_train"] = tr[-1] if tr else None
            row["val"] = vals
            results["variants"][vname] = row  # written now too: a call cut short keeps the training rows
            write_json(path, results)
            from evla_jax.evaluation import evaluate, load_policy

            policy = load_policy(c.workdir)
            if a.save_run == vname:
                import tarfile

                ck = os.path.join(c.workdir, "checkpoints")
                last = max((d for d in os.listdir(ck) if d.isdigit()), key=int)
                with tarfile.open(os.path.join(a.out, f"run_{vname}.tar.gz"), "w:gz") as tf:
                    tf.add(os.path.join(ck, last), arcname=f"{vname}/checkpoints/{last}")
                    for f in os.listdir(c.workdir):
                        if f.endswith((".json", ".jsonl", ".png")):
                            tf.add(os.path.join(c.workdir, f), arcname=f"{vname}/{f}")
            for suite in a.eval_suites.split(","):
                t1 = time.monotonic()
                try:
                    r = evaluate(policy, suite, c.eval.ensembler, a.eval_episodes, a.eval_num_envs,
                                 pipeline.val_seed(c), None, videos=0, progress=False,
                                 tasks=None if suite == "ood_tasks" else eval_tasks, backend=a.backend,
                                 blind=a.blind and suite == "real")
                except Exception as e:  # noqa: BLE001 (one suite's failure keeps the others)
                    row.setdefault("suites", {})[suite] = {"error": f"{type(e).__name__}: {e}"[:300]}
                    continue
                seeing = [x for x in r["records"] if not x.get("blind")]
                cl = {"success": r["success_rate"], "ci95": r["ci95"], "episodes": len(seeing),
                      "seconds": round(time.monotonic() - t1, 1), "per_task": per_task_counts(seeing)}
                if "blind" in r:
                    cl["blind"] = {"success": r["blind"]["success_rate"], "ci95": r["blind"]["ci95"],
                                   "per_task": per_task_counts([x for x in r["records"] if x.get("blind")])}
                row.setdefault("suites", {})[suite] = cl
                if suite == a.eval_suites.split(",")[0]:
                    row["closed_loop"], row["per_task"] = cl, cl["per_task"]
                write_json(path, results)  # a call cut short keeps the suites done
            if a.final_eval_episodes > 0:
                t2 = time.monotonic()
                r = evaluate(policy, c.eval.suite, c.eval.ensembler, a.final_eval_episodes, a.eval_num_envs,
                             pipeline.eval_seed(c), os.path.join(c.workdir, "eval"), videos=1, progress=False,
                             tasks=eval_tasks, backend=a.backend)
                row["final_eval"] = {"seed": pipeline.eval_seed(c), "success": r["success_rate"], "ci95": r["ci95"],
                                     "episodes": sum(x["episodes"] for x in r["per_cell"].values()),
                                     "per_task": per_task_counts(r["records"]), "seconds": round(time.monotonic() - t2, 1)}
            if a.copy_curves and out.get("learning_curve"):
                import shutil

                shutil.copy(out["learning_curve"], os.path.join(a.out, f"curve_{vname}.png"))
        except Exception as e:  # noqa: BLE001 (one failed variant must not lose the others)
            import traceback

            row["error"] = f"{type(e).__name__}: {e}"
            traceback.print_exc()
        results["variants"][vname] = row
        write_json(path, results)

    print("\n========== learning_sweep ==========")
    print(f"device {results['device']}  collect " + ", ".join(
        f"{x['seconds']} s ({x['train_episodes']} eps)" for x in results.get("collect", []))
        + f"  total {time.monotonic() - t_start:.0f} s")
    print(f"{'variant':14s} {'train_s':>7s} {'loss':>6s} {'val_l1':>7s} {'const':>6s} {'ratio':>6s} "
          f"{'corr':>5s} {'success':>8s} {'ci95':>13s}")
    for vname, row in results["variants"].items():
        v = (row.get("val") or [{}])[-1]
        cl = row.get("closed_loop", {})
        ft = row.get("final_train") or {}
        ci = cl.get("ci95", (float("nan"), float("nan")))
        print(f"{vname:14s} {row.get('train_s', 0):7.0f} {ft.get('loss', float('nan')):6.3f} "
              f"{v.get('val_l1', float('nan')):7.4f} {v.get('val_l1_const', float('nan')):6.4f} "
              f"{v.get('val_l1_ratio', float('nan')):6.3f} {v.get('val_corr', float('nan')):5.2f} "
              f"{100 * cl.get('success', float('nan')):7.1f}% [{100 * ci[0]:4.1f},{100 * ci[1]:5.1f}]"
              + (f"  {row['error'][:60]}" if "error" in row else "") + (f"  {row['skipped']}" if "skipped" in row else ""))
        for sname, cl in (row.get("suites") or {}).items():
            if "error" in cl:
                print(f"{'':14s} {sname:10s} {cl['error'][:90]}")
                continue
            lo, hi = cl["ci95"]
            b = cl.get("blind")
            print(f"{'':14s} {sname:10s} {100 * cl['success']:5.1f}% [{100 * lo:4.1f},{100 * hi:5.1f}] of "
                  f"{cl['episodes']}" + (f"; blind {100 * b['success']:.1f}% [{100 * b['ci95'][0]:.1f},"
                                         f"{100 * b['ci95'][1]:.1f}]" if b else ""))
        fe = row.get("final_eval")
        if fe:
            print(f"{'':14s} final evaluation (seed {fe['seed']}): {100 * fe['success']:.1f}% "
                  f"[{100 * fe['ci95'][0]:.1f}, {100 * fe['ci95'][1]:.1f}] of {fe['episodes']} episodes; per task "
                  + " ".join(f"{k}={v[0]}/{v[1]}" for k, v in fe["per_task"].items()))
    write_json(path, results)


if __name__ == "__main__":
    main()
