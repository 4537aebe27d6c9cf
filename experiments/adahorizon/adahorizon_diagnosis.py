"""Why AdaHorizon cuts its chunks in the arm's twin (issue 40): at every cut, which action dim
dominates the MAD, whether the cut-off tail held a planned gripper change, and what that costs per
task, against AR (the same discrete chunk executed whole) on the same episodes.

  nice -n 10 python experiments/adahorizon/adahorizon_diagnosis.py --checkpoint runs/sim_cpu --episodes_per_task 8
  python experiments/adahorizon/adahorizon_diagnosis.py --checkpoint RUN --ensembler adahorizon_norm:threshold=0.3

Episodes: the run's trained tasks, VALIDATION seeds (recipes.pipeline.val_seed; never the
evaluation stream the tables use), episodes 0..n-1 of rollout.episode_keys, MuJoCo C envs, the
policy batched on the CPU (or --platform gpu). The examined ensembler (default the paper's
adahorizon) and --compare (default ar) run side by side in one batch on the same episode keys.
The loop is rollout.run_batch_cpu's (control.apply_prediction, the policy queried only when an
env asks) plus both heads' chunks logged at every query.

A cut is a query whose horizon is below K. Logged per cut: the step s = horizon at which the rule
stopped, the per-dim share of mad_s (|cont - disc|_d / D / mad_s, raw units: what the paper's
rule sums), the dominant dim, the same in normalized units (|.|_d / ((q99 - q01) / 2)), whether
the heads disagree on the gripper there (one > 0.5, the other < 0.5), and whether the discrete
chunk's cut-off tail (steps s..K-1) held a gripper change (its open/closed state differs from the
last executed action's). Writes the per-cut records (JSON lines, gzip) beside the summary
appended to experiments/adahorizon/results/adahorizon_diagnosis_<platform>.json (card, command, date).
Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import gzip
import json
import os
import platform as py_platform
import sys
import tempfile
import time
from collections import Counter, defaultdict

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository
DIMS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="RUN_DIR[:STEP]")
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--ensembler", default="adahorizon", help="name[:key=value...] (evla_jax/actions/names.py)")
    p.add_argument("--compare", default="ar", help="a second ensembler on the same episodes ('' for none)")
    p.add_argument("--tasks", default=None, help="comma-separated (default: the run's trained tasks)")
    p.add_argument("--episodes_per_task", type=int, default=8)
    p.add_argument("--seed", type=int, default=None, help="default: the run's validation seed")
    p.add_argument("--max_steps", type=int, default=0)
    p.add_argument("--time_budget_s", type=float, default=600.0, help="no new task starts after this")
    p.add_argument("--log", default=None,
                   help="per-cut JSON lines .gz (default: RUN_DIR/diagnosis/cuts_<seed>.jsonl.gz)")
    p.add_argument("--no-write", action="store_true", help="append no record to experiments/adahorizon/results/")
    return p.parse_args(argv)


def _bool_mode(x):
    return x > 0.5


def cut_record(cont, disc, h, half, prev_grip):
    """The diagnosis of one cut: cont, disc "K D" (raw), horizon h < K; prev_grip the gripper of
    the last action executed before this chunk (None at the episode start)."""
    import numpy as np

    K, D = cont.shape
    s = int(h)
    diff = np.abs(cont[s] - disc[s])
    mad = float(diff.mean())
    share = (diff / D / mad) if mad > 0 else np.zeros(D)
    norm = diff[:-1] / half
    last = disc[s - 1, -1] if s > 0 else prev_grip
    tail = disc[s:, -1]
    change = bool(last is not None and np.any(_bool_mode(tail) != _bool_mode(last)))
    closes = bool(last is not None and _bool_mode(last) and np.any(~_bool_mode(tail)))
    return {"horizon": s, "mad": mad, "share": np.round(share, 4).tolist(), "dominant": DIMS[int(np.argmax(diff))],
            "norm_pose_mad": float(norm.mean()), "norm_dominant": DIMS[int(np.argmax(norm))],
            "grip_disagree": bool(_bool_mode(cont[s, -1]) != _bool_mode(disc[s, -1])),
            "grip_diff": float(diff[-1]), "tail_grip_change": change, "tail_close": closes}


_STEPS: dict = {}


def run_task(policy, task, groups, keys, half, max_steps):
    """One batch (rollout.run_batch_cpu's loop) logging both heads at every query. Returns
    (success "N", length "N", queries "N", per-env list of query dicts)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from evla_jax.evaluation import control
    from evla_jax.sim import cpu_env

    n = control.num_envs(groups)
    absolute = policy.action_mode == "absolute"
    env = cpu_env.CpuEnv(task, n, image_size=policy.image_size or 64, wrist=policy.needs_wrist,
                         render=bool(policy.needs_images), absolute=absolute,
                         nthread=max(1, min(os.cpu_count() or 1, n)))

    def step(params, cs, obs, task_id, t, done):
        cs = control.mark_done(cs, done)
        need = control.needs_query(cs)
        ctx = {"task_id": jnp.full((n,), task_id, jnp.int32), "t": jnp.asarray(t, jnp.int32),
               "env": jnp.arange(n, dtype=jnp.int32)}
        shape = jax.eval_shape(lambda: policy.apply(params, obs, ctx))
        zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
        pred = jax.lax.cond(jnp.any(need), lambda: policy.apply(params, obs, ctx), lambda: zeros)
        cs, action, log = control.apply_prediction(groups, cs, pred, need, absolute)
        return cs, action, dict(log, cont=pred.cont, disc=pred.disc)

    key = (id(policy), tuple(id(g) for g in groups), absolute)
    if key not in _STEPS:
        _STEPS[key] = jax.jit(step)  # one compile for every task of the run
    jstep = _STEPS[key]
    per_env = [[] for _ in range(n)]
    try:
        params = policy.batch_params(task, keys, "cpu")
        obs = env.reset(keys)
        cs = jax.device_put(control.init_control(groups, policy.chunk_len, policy.action_dim), jax.devices()[0])
        done = np.zeros(n, bool)
        last = [None] * n
        T = min(task.max_steps, max_steps or task.max_steps)
        for t in range(T):
            o = {"image": obs.get("image"), "wrist_image": obs.get("wrist_image"), "proprio": obs["proprio"]}
            cs, action, log = jstep(params, cs, o, 0, t, done)
            log = jax.device_get(log)
            action = np.asarray(action)
            for i in np.nonzero(log["query"])[0]:
                per_env[i].append({"t": t, "h": int(log["horizon"][i]), "cont": log["cont"][i], "disc": log["disc"][i],
                                   "prev_grip": last[i]})
            for i in range(n):
                if not done[i]:
                    last[i] = float(action[i, -1])
            obs, done, _ = env.step(action)
            if done.all():
                break
        cs = control.mark_done(cs, done)
        return env.success.copy(), np.asarray(cs.steps), np.asarray(cs.queries), per_env
    finally:
        env.close()


def summarize(rows):
    """Per task (and 'all'): the table's numbers from per-episode rows."""
    out = {}
    by = defaultdict(list)
    for r in rows:
        by[r["task"]].append(r)
    by["all"] = list(rows)  # last
    for task, rs in by.items():
        ex = [r for r in rs if r["role"] == "examined"]
        cmp_ = {(r["task"], r["episode"]): r for r in rs if r["role"] == "compare"}
        cuts = [c for r in ex for c in r["cuts"]]
        dom = Counter(c["dominant"] for c in cuts)
        ndom = Counter(c["norm_dominant"] for c in cuts)
        n = len(cuts) or 1
        pair = lambda r: cmp_.get((r["task"], r["episode"]))  # noqa: E731  the same episode, compared
        lost = [r for r in ex if not r["success"] and (pair(r) or {}).get("success")]
        won = [r for r in ex if r["success"] and pair(r) and not pair(r)["success"]]
        out[task] = {
            "episodes": len(ex), "success": sum(r["success"] for r in ex),
            "compare_success": sum(r["success"] for r in cmp_.values()) if cmp_ else None,
            "lost_vs_compare": len(lost), "won_vs_compare": len(won),
            "queries": sum(r["queries"] for r in ex), "cuts": len(cuts),
            "steps": sum(r["steps"] for r in ex),
            "compare_steps": sum(r["steps"] for r in cmp_.values()) if cmp_ else None,
            "dominant": {d: round(dom[d] / n, 3) for d in DIMS if dom[d]},
            "norm_dominant": {d: round(ndom[d] / n, 3) for d in DIMS[:-1] if ndom[d]},
            "gripper_share_mean": round(sum(c["share"][-1] for c in cuts) / n, 3),
            "grip_disagree": round(sum(c["grip_disagree"] for c in cuts) / n, 3),
            "tail_grip_change": round(sum(c["tail_grip_change"] for c in cuts) / n, 3),
            "tail_close": round(sum(c["tail_close"] for c in cuts) / n, 3),
            "norm_pose_mad_median": (round(sorted(c["norm_pose_mad"] for c in cuts)[len(cuts) // 2], 4)
                                     if cuts else None),
            "cuts_in_lost_episodes": sum(len(r["cuts"]) for r in lost),
            "tail_close_in_lost": sum(c["tail_close"] for r in lost for c in r["cuts"]),
        }
    return out


def table(summary, compare):
    head = (f"| task | success (examined / {compare or '-'}) | lost / won vs {compare or '-'} | cuts / queries | "
            f"dominant dim at the cut (raw MAD) | gripper share of the MAD | heads disagree on the gripper | "
            f"tail held a gripper change (a close) | dominant dim, normalized |")
    rows = [head, "|" + "---|" * 9]
    for task, s in summary.items():
        dom = ", ".join(f"{d} {100 * v:.0f}%" for d, v in sorted(s["dominant"].items(), key=lambda x: -x[1])[:3])
        ndom = ", ".join(f"{d} {100 * v:.0f}%" for d, v in sorted(s["norm_dominant"].items(), key=lambda x: -x[1])[:3])
        rows.append(f"| {task} | {s['success']} / {s['compare_success']} of {s['episodes']} | {s['lost_vs_compare']} / "
                    f"{s['won_vs_compare']} | {s['cuts']} / {s['queries']} | {dom or '-'} | "
                    f"{100 * s['gripper_share_mean']:.0f}% | {100 * s['grip_disagree']:.0f}% | "
                    f"{100 * s['tail_grip_change']:.0f}% ({100 * s['tail_close']:.0f}%) | {ndom or '-'} |")
    return "\n".join(rows)


def _atomic_json(path, obj):
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".diag_", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, default=str)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def main(argv=None):
    a = parse_args(argv)
    if a.platform == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import ml_collections
    import numpy as np

    from evla_jax.actions import registry
    from evla_jax.evaluation import control, rollout
    from evla_jax.evaluation import policy as P
    from evla_jax.sim import tasks as sim_tasks
    from evla_jax.recipes import pipeline

    run, _, step = a.checkpoint.rpartition(":")
    run, step = (run, int(step)) if run and step.isdigit() else (a.checkpoint, None)
    policy = P.load_policy(run, step=step)
    cfg = ml_collections.ConfigDict(policy.run_config)
    seed = pipeline.val_seed(cfg) if a.seed is None else a.seed
    names = [t for t in a.tasks.split(",") if t] if a.tasks else (pipeline.eval_tasks(cfg) or None)
    suite = sim_tasks.suite("real")
    tasks = [t for t in suite if not names or t.name in names]
    st = policy.statistics.action
    q01, q99 = np.asarray(st.q01, np.float64), np.asarray(st.q99, np.float64)
    half = (q99[:-1] - q01[:-1]) / 2
    specs = [registry.parse_spec(a.ensembler)] + ([registry.parse_spec(a.compare)] if a.compare else [])
    ens = [registry.build(s["name"], {k: v for k, v in s.items() if k != "name"}, chunk_len=policy.chunk_len,
                          action_dim=policy.action_dim, q01=q01, q99=q99) for s in specs]
    n = a.episodes_per_task
    groups = [control.Group(e, n) for e, _ in ens]
    policy.bind([t.instruction for t in tasks])
    rows, t0 = [], time.monotonic()
    print(f"diagnosis: {run} (step {step or 'latest'}), {a.ensembler} vs {a.compare or '-'}, validation seed {seed}, "
          f"{n} episodes per task, {jax.devices()[0].device_kind}", flush=True)
    for ti, task in enumerate(tasks):
        if time.monotonic() - t0 > a.time_budget_s:
            print(f"  time budget reached: {len(tasks) - ti} tasks left out")
            break
        index = [t.name for t in suite].index(task.name)
        ep = np.concatenate([np.arange(n)] * len(groups))
        keys = rollout.episode_keys(seed, "real", index, ep)
        policy.bind([task.instruction])
        t_task = time.monotonic()
        success, length, queries, per_env = run_task(policy, task, groups, keys, half, a.max_steps)
        for row in range(len(ep)):
            role = "examined" if row < n else "compare"
            cuts = []
            if role == "examined":
                for q in per_env[row]:
                    if q["h"] < policy.chunk_len:
                        cuts.append(dict(cut_record(q["cont"], q["disc"], q["h"], half, q["prev_grip"]), t=q["t"]))
            rows.append({"task": task.name, "episode": int(ep[row]), "seed": seed, "role": role,
                         "ensembler": specs[0 if role == "examined" else 1],
                         "success": bool(success[row]), "steps": int(length[row]), "queries": int(queries[row]),
                         "cuts": cuts})
        ok = [int(success[:n].sum())] + ([int(success[n:].sum())] if a.compare else [])
        print(f"  {task.name}: successes {ok} of {n}, {time.monotonic() - t_task:.0f} s", flush=True)
    summary = summarize(rows)
    text = table(summary, a.compare)
    print(text)
    log = a.log or os.path.join(run, "diagnosis", f"cuts_{seed}.jsonl.gz")
    os.makedirs(os.path.dirname(os.path.abspath(log)), exist_ok=True)
    with gzip.open(log + ".tmp", "wt") as f:
        f.writelines(json.dumps(r, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x)) + "\n"
                     for r in rows)
    os.replace(log + ".tmp", log)
    rec = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "command": "python experiments/adahorizon/adahorizon_diagnosis.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "card": jax.devices()[0].device_kind, "host": py_platform.node(), "cpus": os.cpu_count(),
           "checkpoint": a.checkpoint, "seed": seed, "episodes_per_task": n, "ensembler": specs[0],
           "compare": specs[1] if a.compare else None, "seconds": round(time.monotonic() - t0, 1), "log": log,
           "summary": summary, "table": text}
    if not a.no_write:
        path = os.path.join(ROOT, "experiments", "adahorizon", "results", f"adahorizon_diagnosis_{a.platform}.json")
        hist = json.load(open(path)) if os.path.exists(path) else []
        _atomic_json(path, hist + [rec])
    print(f"per-cut log: {log}; {rec['seconds']} s")
    return rec


if __name__ == "__main__":
    main()
