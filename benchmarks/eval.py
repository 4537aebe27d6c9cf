"""Throughput of the batch evaluator: episodes per minute for N environments x policy x ensembler.

  python benchmarks/eval.py                                   # here: debug policy, MuJoCo C, tiny
  python benchmarks/eval.py --platform gpu --size small --num_envs 64 256 1024   # one H100: MJX scan
  python benchmarks/eval.py --checkpoint runs/sim ...         # a trained policy (real episode lengths)
  python benchmarks/eval.py --libero --workers 1 2            # LIBERO: seconds per step and per reset

The policy is the VLA of --size with random weights (or --checkpoint), rendering at its image size;
a random policy never succeeds, so every episode runs its task's full max_steps (the worst case;
--max_steps caps it). For each N and ensembler: the first batch (compile + run) and then
--repeats batches on new episode keys (run only) are timed; episodes/min = N * 60 / run seconds.
`ar` queries the policy every K steps, `act_temporal` every step (the two ends). Prints a table
and appends a record (card, command, date, rows) to benchmarks/results/eval_<platform>.json,
written atomically. Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform as py_platform
import sys
import time



def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--size", default=None, help="model size with random weights (default: debug on cpu, small on gpu)")
    p.add_argument("--checkpoint", default=None, help="a trained policy instead of random weights")
    p.add_argument("--num_envs", type=int, nargs="+", default=None, help="N (default: 2 4 on cpu, 64 256 1024 on gpu)")
    p.add_argument("--ensemblers", nargs="+", default=["ar", "act_temporal"])
    p.add_argument("--task", default="pick_block_away", help="a task of the in-distribution suite")
    p.add_argument("--max_steps", type=int, default=0, help="cap the episode length (default: 10 on cpu, the task's on gpu)")
    p.add_argument("--backend", choices=["auto", "cpu", "mjx"], default="auto")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--libero", action="store_true", help="time LIBERO env steps and resets instead")
    p.add_argument("--workers", type=int, nargs="+", default=[1])
    p.add_argument("--out", default=None)
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    gpu = a.platform == "gpu"
    a.size = a.size or ("small" if gpu else "debug")
    a.num_envs = a.num_envs or ([64, 256, 1024] if gpu else [2, 4])
    a.max_steps = a.max_steps or (0 if gpu else 10)
    if min(a.num_envs) < 1 or a.repeats < 1:
        p.error("--num_envs and --repeats must be >= 1")
    return a


def random_policy(size: str):
    import jax
    import numpy as np
    from flax import nnx

    from evla_jax.actions.tokenizer import ByteTokenizer
    from evla_jax.data.statistics import ArrayStats, DatasetStatistics
    from evla_jax.evaluation.policy import VLAPolicy
    from evla_jax.models.config import get_model_config

    cfg = get_model_config(size)
    if cfg.vocab_size != 515:
        raise SystemExit(f"--size={size}: random-weight runs use the byte tokenizer (debug, small); "
                         f"pass --checkpoint for other sizes")
    graphdef, state = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    state = jax.jit(lambda: nnx.split(cfg.create(jax.random.key(0)))[1])()
    g = np.random.default_rng(0)
    a = g.normal(scale=0.01, size=(1000, 7)).astype(np.float32)
    a[:, 6] = g.integers(0, 2, 1000)  # gripper 1 open .. 0 closed
    stats = DatasetStatistics("evla_sim_real", ArrayStats.of(a, [True] * 6 + [False]),
                              ArrayStats.of(g.normal(size=(1000, 8)).astype(np.float32), [True] * 8), 1000, 10)
    return VLAPolicy(cfg, graphdef, (state,), stats, ByteTokenizer(), name=f"{size}-random")


def bench_sim(a):
    import numpy as np

    from evla_jax.actions.registry import get_ensembler
    from evla_jax.evaluation import control, rollout
    from evla_jax.evaluation.policy import load_policy
    from evla_jax.sim import tasks as sim_tasks

    policy = load_policy(a.checkpoint) if a.checkpoint else random_policy(a.size)
    task = sim_tasks.get_task(f"real/{a.task}")
    if a.max_steps:
        task = dataclasses.replace(task, max_steps=min(task.max_steps, a.max_steps))
    policy.bind([task.instruction])
    backend = rollout.default_backend() if a.backend == "auto" else a.backend
    rows = []
    for name in a.ensemblers:
        ens = get_ensembler(name)
        for n in a.num_envs:
            groups = [control.Group(ens, n)]
            times = []
            for r in range(1 + a.repeats):
                keys = rollout.episode_keys(1000 + r, "real", 0, np.arange(n))
                t0 = time.perf_counter()
                res = rollout.run_batch(backend, policy, groups, task, 0, keys, render_size=policy.image_size)
                times.append(time.perf_counter() - t0)
            run = min(times[1:])
            steps = int(res.length.max())
            row = {"ensembler": name, "num_envs": n, "backend": backend, "steps": steps,
                   "first_s": round(times[0], 2), "run_s": round(run, 3),
                   "episodes_per_min": round(n * 60 / run, 1), "env_steps_per_s": round(n * steps / run, 1),
                   "policy_calls": int(res.query.any(1).sum()), "success": int(res.success.sum())}
            rows.append(row)
            print(f"{name:13s} N={n:5d} {backend:4s} T={steps:4d} first {row['first_s']:8.2f}s  run {run:8.3f}s  "
                  f"{row['episodes_per_min']:9.1f} ep/min  {row['env_steps_per_s']:9.1f} env-steps/s  "
                  f"{row['policy_calls']} policy calls", flush=True)
    return {"policy": policy.name, "size": a.size, "task": a.task, "rows": rows}


def bench_libero(a):
    import numpy as np

    from evla_jax.evaluation import libero

    why = libero.available()
    if why:
        raise SystemExit(why)
    rows = []
    for w in a.workers:
        pool = libero._Pool(w, "libero_spatial", False, 7, libero.RESOLUTION)
        try:
            t0 = time.perf_counter()
            for i in range(w):
                pool.send(i, ("reset", 0, i))
            for i in range(w):
                pool.recv(i)
            first = time.perf_counter() - t0  # env construction + the first reset (once per task)
            t0 = time.perf_counter()
            for i in range(w):
                pool.send(i, ("reset", 0, i))
            for i in range(w):
                pool.recv(i)
            reset = time.perf_counter() - t0
            n = 20
            t0 = time.perf_counter()
            for _ in range(n):
                for i in range(w):
                    pool.send(i, ("step", np.array([0, 0, 0, 0, 0, 0, 1.0])))
                for i in range(w):
                    pool.recv(i)
            step = (time.perf_counter() - t0) / n
        finally:
            pool.close()
        # a full suite: 10 tasks x 50 trials over w workers in lockstep; worst case every episode
        # runs 10 wait + max_steps policy steps (a policy that succeeds ends episodes earlier)
        per_ep = reset + (libero.NUM_STEPS_WAIT + libero.MAX_STEPS["libero_spatial"]) * step
        row = {"workers": w, "make_and_first_reset_s": round(first, 1), "reset_s": round(reset, 2),
               "step_s": round(step, 3), "worst_episode_s": round(per_ep, 1),
               "spatial_suite_worst_h": round(500 / w * per_ep / 3600, 2)}
        rows.append(row)
        print(row, flush=True)
    return {"libero": rows}


def main(argv=None):
    a = parse_args(argv)
    if a.platform == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    dev = jax.devices()[0]
    body = bench_libero(a) if a.libero else bench_sim(a)
    rec = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "command": " ".join(sys.argv),
           "card": getattr(dev, "device_kind", str(dev)), "host": py_platform.node(), "cpus": os.cpu_count(),
           "jax": jax.__version__, **body}
    if a.no_write:
        return rec
    out = a.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"eval_{a.platform}.json")
    from benchmarks.common import append_record

    append_record(out, rec)
    return rec


if __name__ == "__main__":
    main()
