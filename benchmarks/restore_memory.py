"""Peak host memory of restoring a policy from a training checkpoint: the whole TrainState
(optimizer built, AdamW moments read; what evaluation and export did before issue 20) against
checkpoints.restore_policy (Orbax partial restore of the weights only).

  python benchmarks/restore_memory.py                       # the `small` model (configs/sim.py:gpu), CPU
  python benchmarks/restore_memory.py --config-variant debug --repeats 1    # the debug model: a rehearsal
  python benchmarks/restore_memory.py --platform gpu        # the same on the GPU host

It writes one train.py-style checkpoint (random weights, random AdamW moments of the trainable
weights, the run's config and statistics) under --dir, then restores it in a FRESH subprocess per
method and repeat, reporting ru_maxrss (peak resident set of that process, MiB) after the imports
and the abstract model (`base`) and after the restore (`peak`), the bytes TensorStore read from
disk, and the seconds. Linux carries ru_maxrss across exec (the parent's high-water mark at the
fork), so this process never imports jax: the checkpoint is written by a child too, and VmHWM
(/proc/self/status, per address space) is reported beside ru_maxrss as a cross-check. Prints a table and appends a record (machine, command, date, numbers) to
benchmarks/results/restore_memory_<platform>.json, written atomically. Measures only.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform as py_platform
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r"""
import json, os, resource, sys, time
method, run = sys.argv[1], sys.argv[2]
import jax, jax.numpy as jnp
import tensorstore as ts
from flax import nnx
from evla_jax import checkpoints as C

def rss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux

def hwm_mib():  # the same high-water mark from the kernel's per-address-space counter
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")

def bytes_read():
    m = ts.experimental_collect_matching_metrics("/tensorstore/kvstore/file/bytes_read")
    return int(sum(v["value"] for v in m[0]["values"])) if m else 0

meta = C.Checkpointer(C.checkpoint_dir(run), async_save=False).restore_metadata()
mcfg = C.model_config_from(meta["config"])
jax.block_until_ready(nnx.eval_shape(lambda: mcfg.create(jax.random.PRNGKey(0))))
base, base_hwm, b0, t0 = rss_mib(), hwm_mib(), bytes_read(), time.perf_counter()
if method == "restore_policy":
    _, _, params, _ = C.restore_policy(run)
    leaves = jax.tree_util.tree_leaves(params)
elif method == "full_train_state":  # what evaluation/policy.py:abstract_train_state + restore did
    import ml_collections
    from evla_jax.models.lora import trainable_filter
    from evla_jax.training.optimizer import OptimizerConfig, make_optimizer
    from evla_jax.training.state import TrainState
    config = ml_collections.ConfigDict(meta["config"])
    tx = make_optimizer(OptimizerConfig(**dict(config.optim)))
    rng = jax.random.PRNGKey(0)
    def init():
        _, tr, fr = nnx.split(mcfg.create(rng), trainable_filter(mcfg), ...)
        return TrainState(step=jnp.zeros((), jnp.int32), trainable=tr, frozen=fr, opt_state=tx.init(tr), rng=rng)
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev),
                                      jax.eval_shape(init))
    ck = C.Checkpointer(C.checkpoint_dir(run), async_save=False)
    state = ck.restore(abstract)["state"]
    ck.close()
    leaves = jax.tree_util.tree_leaves((state.trainable, state.frozen))
else:
    raise SystemExit(f"unknown method {method}")
jax.block_until_ready(leaves)
print("RESULT" + json.dumps({"method": method, "base_mib": base, "peak_mib": rss_mib(),
                             "base_hwm_mib": base_hwm, "peak_hwm_mib": hwm_mib(),
                             "read_mib": (bytes_read() - b0) / 2**20, "seconds": time.perf_counter() - t0,
                             "weights_mib": sum(x.nbytes for x in leaves) / 2**20}))
"""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--config-variant", default="gpu", help="configs/sim.py variant (gpu: the small model)")
    p.add_argument("--size", default=None, help="override the config's model.size (e.g. debug)")
    p.add_argument("--repeats", type=int, default=2, help="fresh processes per method")
    p.add_argument("--dir", default=None, help="where the checkpoint goes (default: a temp folder, removed); "
                   "a checkpoint this script wrote there before is reused")
    p.add_argument("--write-only", default=None, help=argparse.SUPPRESS)  # child: write RUN, print its info
    p.add_argument("--out", default=None, help="results JSON (default benchmarks/results/restore_memory_<platform>.json)")
    return p.parse_args(argv)


def write_checkpoint(run: str, variant: str, size: str | None) -> dict:
    """A train.py-style checkpoint with random values, drawn on the host (no init program)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from configs.sim import get_config
    from evla_jax.models.lora import trainable_filter
    from evla_jax.checkpoints import Checkpointer, model_config_from
    from evla_jax.training.optimizer import OptimizerConfig, make_optimizer
    from evla_jax.training.state import TrainState

    c = get_config(variant)
    if size:
        c.model.size = size
    c.workdir = run
    mcfg = model_config_from(c)
    g = np.random.default_rng(0)

    def fill(x):
        if jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(g.standard_normal(x.shape, dtype=np.float32).astype(x.dtype) * 0.02)
        return jnp.zeros(x.shape, x.dtype)

    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: mcfg.create(jax.random.PRNGKey(0))))
    model = nnx.merge(graphdef, jax.tree_util.tree_map(fill, abstract))
    _, trainable, frozen = nnx.split(model, trainable_filter(mcfg), ...)
    tx = make_optimizer(OptimizerConfig(**dict(c.optim)))
    opt_state = jax.tree_util.tree_map(fill, jax.eval_shape(tx.init, trainable))
    state = TrainState(step=jnp.int32(1), trainable=trainable, frozen=frozen, opt_state=opt_state,
                       rng=jax.random.PRNGKey(1))
    ck = Checkpointer(os.path.join(run, "checkpoints"), async_save=False)
    stats = {"evla_sim_real": {"action": {k: [0.0] * 7 for k in ("mean", "std", "min", "max", "q01")}
                               | {"q99": [1.0] * 7, "mask": [True] * 6 + [False]}}}
    ck.save(1, state, config=json.loads(c.to_json_best_effort()), dataset_statistics=stats, force=True)
    ck.close()
    mib = lambda t: sum(x.nbytes for x in jax.tree_util.tree_leaves(t)) / 2**20  # noqa: E731
    return {"model": mcfg.name, "lora_rank": mcfg.lora_rank, "weights_mib": mib((trainable, frozen)),
            "opt_state_mib": mib(opt_state)}


def measure(method: str, run: str, platform: str) -> dict:
    env = dict(os.environ, PYTHONPATH=ROOT)
    if platform == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
    r = subprocess.run([sys.executable, "-c", CHILD, method, run], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"{method} failed:\n{r.stderr[-3000:]}")
    return json.loads([x for x in r.stdout.splitlines() if x.startswith("RESULT")][-1][6:])


def _append_atomic(path: str, record: dict) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    data = json.load(open(path)) if os.path.isfile(path) else []
    data.append(record)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".restore_memory.")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.platform == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    if a.write_only:
        info = write_checkpoint(a.write_only, a.config_variant, a.size)
        with open(os.path.join(a.write_only, "benchmark_info.json"), "w") as f:
            json.dump(info, f)
        return 0
    tmp = a.dir or tempfile.mkdtemp(prefix="restore_memory_")
    run = os.path.join(tmp, "run")
    try:
        info_file = os.path.join(run, "benchmark_info.json")
        if not os.path.isfile(info_file):
            cmd = [sys.executable, os.path.abspath(__file__), "--write-only", run, "--platform", a.platform,
                   "--config-variant", a.config_variant] + (["--size", a.size] if a.size else [])
            subprocess.run(cmd, check=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT), timeout=3600)
        info = json.load(open(info_file))
        rows = [measure(m, run, a.platform) for _ in range(a.repeats)
                for m in ("full_train_state", "restore_policy")]
    finally:
        if a.dir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"model {info['model']} (lora_rank {info['lora_rank']}): weights {info['weights_mib']:.1f} MiB, "
          f"AdamW state {info['opt_state_mib']:.1f} MiB")
    print(f"{'method':<18} {'base MiB':>9} {'peak MiB':>9} {'peak-base':>9} {'VmHWM':>9} {'read MiB':>9} {'s':>6}")
    for r in rows:
        print(f"{r['method']:<18} {r['base_mib']:9.1f} {r['peak_mib']:9.1f} {r['peak_mib'] - r['base_mib']:9.1f} "
              f"{r['peak_hwm_mib']:9.1f} {r['read_mib']:9.1f} {r['seconds']:6.1f}")
    record = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": f"{py_platform.node()} {py_platform.processor() or py_platform.machine()}",
              "platform": a.platform, "command": " ".join(["python"] + sys.argv), **info, "rows": rows}
    _append_atomic(a.out or os.path.join(ROOT, "benchmarks", "results", f"restore_memory_{a.platform}.json"),
                   record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
