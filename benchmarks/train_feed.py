"""Training steps/s fed by the host loader against device-resident data (config.data.device_resident,
data/device.py), side by side, through train_from_config on the same in-memory episodes (issue 41).

  python benchmarks/train_feed.py                                   # CPU: the debug model (sim.py:debug)
  python benchmarks/train_feed.py --platform gpu --variant gpu      # GPU: `small` at 112 px, batch 64,
                                                                    # the :gpu recipe's 150 x 12 episodes

The episodes are random (images, states, actions; steps/s does not depend on what they show):
--episodes of --episode_len frames at the model's image size, --tasks instructions. Each mode trains
--steps steps in a fresh workdir; steps/s is the median of the trainer's logged rates after the
first (compile) row. `setup s` is the device path's one-time build + placement of every frame.
The CPU's numbers are not a GPU's: on the CPU the model's step dominates either way.
Writes benchmarks/results/train_feed_<platform>.json (card, command, date) unless --out.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--variant", default=None, help="configs/sim.py variant (cpu: debug, gpu: gpu)")
    p.add_argument("--episodes", type=int, default=None, help="cpu: 24, gpu: 1800 (150 x 12 tasks)")
    p.add_argument("--episode_len", type=int, default=40)
    p.add_argument("--tasks", type=int, default=12)
    p.add_argument("--steps", type=int, default=None, help="per mode (cpu: 30, gpu: 400)")
    p.add_argument("--batch", type=int, default=None, help="default: the variant's (debug: 8 here)")
    p.add_argument("--modes", default="host,device")
    p.add_argument("--work", default="/tmp/evla_train_feed")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    gpu = a.platform == "gpu"
    a.variant = a.variant or ("gpu" if gpu else "debug")
    a.episodes = a.episodes or (1800 if gpu else 24)
    a.steps = a.steps or (400 if gpu else 30)
    return a


def episodes(ds, n, t_len, size, tasks, seed=0):
    """n random episodes into MemoryDataset `ds` (a pool of 256 random frames, reused), with the
    instructions of the first `tasks` tasks of the sim's suite (what the tokenizers are sized for)."""
    from evla_jax.sim import tasks as sim_tasks

    texts = [t.instruction for t in sim_tasks.suite("real")][:tasks]
    rng = np.random.default_rng(seed)
    pool = rng.integers(0, 256, (256, size, size, 3), dtype=np.uint8)
    for e in range(n):
        a = rng.normal(0, 0.1, (t_len, 7)).astype(np.float32)
        a[:, 6] = rng.choice([-1.0, 1.0], t_len)
        ds.add_episode(dict(image=pool[rng.integers(0, len(pool), t_len)],
                            state=rng.normal(size=(t_len, 8)).astype(np.float32), action=a,
                            language_instruction=texts[e % len(texts)]))


def run_mode(a, mode, ds, log):
    from configs.sim import get_config
    from evla_jax.data import device
    from evla_jax.recipes import pipeline

    c = get_config(a.variant)
    c.workdir = os.path.join(a.work, mode)
    shutil.rmtree(c.workdir, ignore_errors=True)
    c.data.source, c.eval.enabled, c.collect.val_episodes, c.train.eval_every = "memory", False, 0, 0
    c.data.device_resident = mode == "device"
    c.data.head_frames, c.data.head_repeat = 8, 3  # the :gpu recipe's sampling (debug has none)
    if a.batch:
        c.train.batch_size = a.batch
    elif a.variant == "debug":
        c.train.batch_size = 8
    c.train.steps = c.optim.total_steps = c.train.save_every = a.steps
    c.optim.warmup_steps = min(int(c.optim.warmup_steps), a.steps // 10)
    c.train.log_every = max(1, min(10, a.steps // 6))
    c.train.async_save = False
    c.data.shuffle_buffer = max(int(c.data.shuffle_buffer), ds.num_steps)  # as gpu_recipe.py
    timing = {}
    real = device.device_source

    def timed(*args, **kw):
        t0 = time.perf_counter()
        src = real(*args, **kw)
        timing["build_s"] = time.perf_counter() - t0
        timing["device_gib"] = src.frames.nbytes / 2**30
        return src

    device.device_source = timed
    lines = []

    def keep(s):
        lines.append(s)
        log(s)

    t0 = time.perf_counter()
    try:
        out = pipeline.train_from_config(c, log=keep, memory={ds.name: ds}, progress=False)
    finally:
        device.device_source = real
    wall = time.perf_counter() - t0
    bs = int(c.train.batch_size)
    rows = [h for h in out["train"]["history"] if h.get("kind", "train") == "train"]
    rates = [h["samples_per_s"] for h in rows]
    sps = float(np.median(rates[1:] or rates)) / bs
    compile_s = next((float(s.split()[2]) for s in lines if s.startswith("compiled in")), None)
    return dict(mode=mode, variant=a.variant, batch=bs, steps=a.steps, steps_per_s=sps, samples_per_s=sps * bs,
                wall_s=wall, compile_s=compile_s, loss_first=rows[0]["loss"], loss_last=rows[-1]["loss"],
                setup_s=timing.get("build_s"), device_gib=timing.get("device_gib"))


def table(rows):
    lines = [f"{'mode':16s} {'steps/s':>8s} {'samples/s':>9s} {'compile s':>9s} {'setup s':>7s} "
             f"{'device GiB':>10s} {'wall s':>7s} {'loss first/last':>16s}"]
    f = lambda v, fmt: format(v, fmt) if v is not None else format("-", ">" + fmt.split(".")[0])  # noqa: E731
    for r in rows:
        lines.append(f"{r['mode']:16s} {r['steps_per_s']:8.2f} {r['samples_per_s']:9.1f} "
                     f"{f(r['compile_s'], '9.0f')} {f(r['setup_s'], '7.2f')} {f(r['device_gib'], '10.3f')} "
                     f"{r['wall_s']:7.1f} {r['loss_first']:7.3f}/{r['loss_last']:.3f}")
    by = {r["mode"]: r for r in rows}
    if "host" in by and "device" in by:
        lines.append(f"device-resident / host-fed: {by['device']['steps_per_s'] / by['host']['steps_per_s']:.2f}x")
    return "\n".join(lines)


def main(argv=None):
    a = parse_args(argv)
    if a.platform == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    for mod in ("tensorflow", "tensorflow_datasets"):  # absent on the GPU image: the memory path needs neither
        sys.modules.setdefault(mod, None)
    import jax

    from configs.sim import get_config
    from evla_jax.data.memory import MemoryDataset
    from evla_jax.training import trainer

    log = lambda s: print(f"[train_feed {time.strftime('%H:%M:%S')}] {s}", flush=True)  # noqa: E731
    c = get_config(a.variant)
    mcfg = trainer.model_config_from(c)
    ds = MemoryDataset(c.data.datasets[0][0], image_size=mcfg.image_size)
    t0 = time.perf_counter()
    episodes(ds, a.episodes, a.episode_len, mcfg.image_size, a.tasks)
    log(f"{ds.num_episodes} random episodes, {ds.num_steps} frames at {mcfg.image_size} px "
        f"in {time.perf_counter() - t0:.0f} s")
    rows = []
    for mode in a.modes.split(","):
        log(f"--- {mode}")
        rows.append(run_mode(a, mode, ds, log))
        log(json.dumps(rows[-1]))
    dev = jax.devices()[0]
    print("\n========== train_feed ==========")
    print(f"device {dev.platform}:{getattr(dev, 'device_kind', '')}  model {mcfg.name}  "
          f"{ds.num_steps} frames at {mcfg.image_size} px")
    print(table(rows))
    rec = dict(benchmark="train_feed", device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
               jax=jax.__version__, command=" ".join(["benchmarks/train_feed.py"] + sys.argv[1:]),
               date=datetime.datetime.now().isoformat(timespec="seconds"), frames=ds.num_steps,
               episodes=ds.num_episodes, image_size=mcfg.image_size, cpu_count=os.cpu_count(),
               load_avg=os.getloadavg()[0], rows=rows)
    out = a.out or os.path.join(ROOT, "benchmarks", "results", f"train_feed_{a.platform}.json")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = f"{out}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(rec, f, indent=1)
    os.replace(tmp, out)
    print(f"written: {out}")


if __name__ == "__main__":
    main()
