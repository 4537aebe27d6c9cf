"""Cost of AdaHorizon and the baseline ensemblers per call: standalone (one env) and per
environment inside a batch, jitted, on CPU or GPU. The paper reports 0.9 ms of AdaHorizon
overhead per query (Table II).

  python benchmarks/adahorizon.py --platform cpu                    # here (2 shared cores)
  python benchmarks/adahorizon.py --platform gpu --batch 1 1024 8192 --iters 500

Each timed call includes the dispatch and waits for the result (block_until_ready); the
"to host" rows also copy horizon + actions back to NumPy, which is what a deploy loop pays.
`numpy-ref` is a plain-Python Algorithm 1 on host arrays for comparison.
Prints a table and appends a record (card, command, date, numbers) to
benchmarks/results/adahorizon_<platform>.json, written atomically. Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform as py_platform
import statistics
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 1024], help="batch sizes (envs)")
    p.add_argument("--chunk", type=int, default=8, help="K, actions per chunk")
    p.add_argument("--dim", type=int, default=7, help="D, action dims")
    p.add_argument("--iters", type=int, default=200, help="timed calls per case")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--ensemblers", nargs="*", default=None, help="names (default: all)")
    p.add_argument(
        "--out",
        default=None,
        help="results file (default benchmarks/results/adahorizon_<platform>.json)",
    )
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if min(a.batch) < 1 or a.iters < 1 or a.chunk < 1 or a.dim < 2:
        p.error("--batch, --iters, --chunk must be >= 1 and --dim >= 2")
    return a


def _time(fn, iters, warmup):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return statistics.median(ts) * 1e6, ts[min(len(ts) - 1, int(0.9 * len(ts)))] * 1e6


def _numpy_algorithm1(cont, disc, ctr, thr=0.03, rthr=0.06, min_actions=4, mrc=8, ntt=2):
    import numpy as np

    mad = np.abs(cont - disc).mean(-1)
    if min_actions > 1 and bool((mad[:min_actions] > rthr).any()):
        ctr[0] += 1
    ctr[1] = max(ctr[1], ctr[0])
    if ctr[1] >= mrc and ctr[0] >= ntt:
        return disc, len(mad), mad
    h = min_actions
    for t in range(min_actions, len(mad)):
        if not mad[t] < thr:
            break
        h = t + 1
    return disc[:h], h, mad


def main(argv=None):
    a = parse_args(argv)
    os.environ["JAX_PLATFORMS"] = {"cpu": "cpu", "gpu": "cuda"}[a.platform]
    import jax
    import jax.numpy as jnp
    import numpy as np

    from evla_jax.actions import adahorizon as ada
    from evla_jax.actions import ensemblers as ens
    from evla_jax.actions import registry

    dev = jax.devices()[0]
    K, D = a.chunk, a.dim
    rng = np.random.default_rng(0)
    names = a.ensemblers if a.ensemblers else list(registry.NAMES)
    rows = []

    def add(case, batch, fn, *args):
        med, p90 = _time(lambda: fn(*args), a.iters, a.warmup)
        rows.append(
            {
                "case": case,
                "batch": batch,
                "median_us": med,
                "p90_us": p90,
                "per_env_us": med / batch,
            }
        )

    def synced(f):
        return lambda *args: jax.block_until_ready(f(*args))

    def to_host(f):
        def call(*args):  # horizon + actions back to NumPy, as a deploy loop does
            out = f(*args)
            out = out[1] if isinstance(out[1], ens.EnsembleOutput) else out[0]
            return np.asarray(out.horizon), np.asarray(out.actions)

        return call

    # numpy reference (host, one env)
    c1 = rng.normal(size=(K, D)).astype(np.float32) * 0.02
    d1 = c1 + rng.normal(size=(K, D)).astype(np.float32) * 0.03
    add("numpy-ref adahorizon", 1, _numpy_algorithm1, c1, d1, [0, 0])

    # the dispatch floor: a jitted function that returns its input
    add("jit floor (x + 0)", 1, synced(jax.jit(lambda x: x + 0)), jax.device_put(c1))

    # standalone pure function, one env; config leaves on the device like the other inputs
    cfg = jax.device_put(ada.AdaHorizonConfig(min_actions=min(4, K)))
    single = jax.jit(ada.adahorizon)
    args1 = (jax.device_put(c1), jax.device_put(d1), ada.AdaHorizonState.zeros(), cfg)
    add("adahorizon fn", 1, synced(single), *args1)
    add("adahorizon fn, to host", 1, to_host(single), *args1)

    batched_fn = jax.jit(jax.vmap(ada.adahorizon, in_axes=(0, 0, 0, None)))
    for B in a.batch:
        cont = rng.normal(size=(B, K, D)).astype(np.float32) * 0.02
        disc = jax.device_put(cont + rng.normal(size=(B, K, D)).astype(np.float32) * 0.03)
        cont = jax.device_put(cont)
        conf = jax.device_put(rng.uniform(0.5, 1.0, size=(B, K, D)).astype(np.float32))
        add(
            "adahorizon fn vmapped",
            B,
            synced(batched_fn),
            cont,
            disc,
            ada.AdaHorizonState.zeros((B,)),
            cfg,
        )
        pred = ens.ChunkPrediction(cont, disc, conf)
        query = jnp.ones((B,), bool)
        for name in names:
            opts = {"chunk_len": K, "action_dim": D}
            if name == "adahorizon":
                opts["min_actions"] = min(4, K)
            e = registry.get_ensembler(name, **opts)
            step = jax.jit(e.step)
            add(f"ensembler {name}", B, synced(step), e.init(B), pred, query)
            add(f"ensembler {name}, to host", B, to_host(step), e.init(B), pred, query)

    card = getattr(dev, "device_kind", str(dev))
    print(
        f"\nAdaHorizon / ensembler cost per call on {a.platform} ({card}), K={K} D={D}, "
        f"{a.iters} calls, jax {jax.__version__}. Paper: 0.9 ms AdaHorizon overhead.\n"
    )
    hdr = f"{'case':34s} {'batch':>6s} {'median us':>10s} {'p90 us':>10s} {'per env us':>11s}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(
            f"{r['case']:34s} {r['batch']:6d} {r['median_us']:10.1f} {r['p90_us']:10.1f} {r['per_env_us']:11.3f}"
        )

    if a.no_write:
        return rows
    out = a.out or os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "results", f"adahorizon_{a.platform}.json"
    )
    os.makedirs(os.path.dirname(out), exist_ok=True)
    record = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "platform": a.platform,
        "card": card,
        "jax": jax.__version__,
        "host": py_platform.node(),
        "cpus": os.cpu_count(),
        "chunk": K,
        "dim": D,
        "iters": a.iters,
        "rows": rows,
        "paper_overhead_ms": 0.9,
    }
    from benchmarks.common import append_record

    append_record(out, record)
    return rows


if __name__ == "__main__":
    main()
