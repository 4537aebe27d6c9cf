"""What the CPU default's train step costs, and what each of its speed settings buys.

  python benchmarks/cpu_step.py                      # the four variants below, side by side
  python benchmarks/cpu_step.py --steps 30 --repeats 2

configs/sim.py:cpu's model and batch (fake batches of its exact shapes), one process per variant
and repeat (XLA flags are per process), variants interleaved so a noisy machine hurts them alike:
  before        OpenVLA's prompt template, 160 text tokens, jax.nn.dot_product_attention, 1 device
  bare          the bare prompt (the instruction alone), 116 text tokens
  bare+matmul   and the attention as explicit matmuls (layers.attention "matmul")
  default       and two host devices (train.host_devices=2): today's configs/sim.py:cpu
  words         and the built-in word tokenizer (model.tokenizer="builtin:words", vocab_size 572):
                76 text tokens instead of 116 (an option; docs/learning.md 2.8)
Prints the median step time of each, writes benchmarks/results/cpu_step.json (machine, command,
date, load average before and after). Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

VARIANTS = {
    "before": dict(prompt="openvla", max_tokens=160, attention_impl=None, host_devices=0),
    "bare": dict(prompt="bare", max_tokens=116, attention_impl=None, host_devices=0),
    "bare+matmul": dict(prompt="bare", max_tokens=116, attention_impl="matmul", host_devices=0),
    "default": dict(prompt="bare", max_tokens=116, attention_impl="matmul", host_devices=2),
    # the instruction in the word tokenizer: the longest of every suite in 13 tokens instead of 57
    "words": dict(prompt="bare", max_tokens=76, attention_impl="matmul", host_devices=2,
                  overrides=dict(vocab_size=572)),
    # candidate perception upgrades of the default (issue 16, session 5): wider towers, finer images
    "mini-towers": dict(prompt="bare", max_tokens=116, attention_impl="matmul", host_devices=2,
                        overrides=dict(dino="mini/14", siglip="mini/14")),
    "112px-p28": dict(prompt="bare", max_tokens=116, attention_impl="matmul", host_devices=2,
                      overrides=dict(image_size=112, dino="mu/28", siglip="mu-so/28")),
    # the decoder's layers unrolled instead of one lax.scan over stacked weights (session 8: no faster)
    "unrolled": dict(prompt="bare", max_tokens=116, attention_impl="matmul", host_devices=2,
                     overrides=dict(scan_layers=False)),
    "84px-p14": dict(prompt="bare", max_tokens=116, attention_impl="matmul", host_devices=2,
                     overrides=dict(image_size=84)),
}

CHILD = r'''
import json, sys, time
v = json.loads(sys.argv[1]); steps = int(sys.argv[2])
from evla_jax import cli
cli.host_devices(v["host_devices"])
import jax, numpy as np
from configs.sim import get_config
from evla_jax.training import sharding as shd, trainer
c = get_config("cpu")
for k in ("prompt", "max_tokens", "attention_impl"):
    c.model.overrides[k] = v[k]
for k, x in v.get("overrides", {}).items():
    c.model.overrides[k] = x
b = trainer.build(c)
src = trainer.FakeSource(b.model_config, int(c.train.batch_size))
state = b.state
t0 = time.perf_counter()
state, m = b.step_fn(state, *shd.shard_batch(next(src), b.mesh)); jax.block_until_ready(m)
compile_s = time.perf_counter() - t0
times = []
for _ in range(steps + 2):
    batch = shd.shard_batch(next(src), b.mesh)
    t = time.perf_counter(); state, m = b.step_fn(state, *batch); jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
times = times[2:]
print("RESULT", json.dumps({"median_s": float(np.median(times)), "min_s": float(np.min(times)),
                            "compile_s": compile_s, "devices": len(b.mesh.devices.flat),
                            "seq_len": b.model_config.max_tokens + b.model_config.num_inserted}))
'''


def run_variant(name: str, steps: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    p = subprocess.run([sys.executable, "-c", CHILD, json.dumps(VARIANTS[name]), str(steps)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"exit {p.returncode}"}
    return json.loads(p.stdout.split("RESULT", 1)[1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per process (after 2 warm-up steps)")
    ap.add_argument("--repeats", type=int, default=2, help="processes per variant, interleaved")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "cpu_step.json"))
    a = ap.parse_args(argv)
    from benchmarks import common  # jax and flax: after the arguments (the children set XLA's flags)

    load0 = os.getloadavg()
    runs = {n: [] for n in a.variants}
    for r in range(a.repeats):
        for n in a.variants:
            res = run_variant(n, a.steps)
            runs[n].append(res)
            print(f"repeat {r + 1}/{a.repeats} {n}: {res}", flush=True)
    rows = []
    for n in a.variants:
        ok = [x for x in runs[n] if "error" not in x]
        med = sorted(x["median_s"] for x in ok)[len(ok) // 2] if ok else float("nan")
        rows.append({"variant": n, **VARIANTS[n], "step_s": med, "runs": runs[n],
                     "seq_len": ok[0]["seq_len"] if ok else None})
    base = rows[0]["step_s"]
    print(f"\n{'variant':<13} {'seq':>4} {'devices':>7} {'step s':>7} {'steps/s':>7} {'vs ' + rows[0]['variant']:>10}")
    for r in rows:
        print(f"{r['variant']:<13} {r['seq_len'] or 0:>4} {max(r['host_devices'], 1):>7} {r['step_s']:>7.3f} "
              f"{1 / r['step_s']:>7.2f} {base / r['step_s']:>9.2f}x")
    rec = {**common.record_header("cpu_step.py", argv),
           "load_average_before": load0, "load_average_after": os.getloadavg(),
           "batch": 16, "rows": rows}
    common.write_record(a.out, rec)


if __name__ == "__main__":
    main()
