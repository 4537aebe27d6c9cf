"""Where the device time goes: a table of kernels from a `jax.profiler` trace (xplane.pb).

    python benchmarks/profile_summary.py TRACE.xplane.pb [--iterations N] [--top 25]

Reads the device planes ("/device:GPU:0", ...) with `jax.profiler.ProfileData` (no TensorFlow or
TensorBoard needed), keeps the kernel lines ("Stream #..."), and reports per iteration:
  * busy time (union of kernel intervals) against the span from the first kernel to the last:
    the difference is time the GPU sat idle between kernels (launch gaps, host work);
  * time per category: gemm (cuBLAS / cuBLASLt / CUTLASS / Triton matmuls), attention (cuDNN /
    flash kernels), fusion (XLA's elementwise and reduction kernels), copy (memcpy / transposes),
    other; the kernel count per category;
  * the top kernels by total time, with the XLA op (hlo_op) that launched them when recorded.
Used by policy_latency.py --profile on the device; runs anywhere on a copied trace file.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import re
import tempfile

_CATEGORIES = (
    ("attention", re.compile(r"cudnn|flash|fmha|sdpa|attention|softmax_?fwd", re.I)),
    ("gemm", re.compile(r"gemm|cutlass|xmma|nvjet|sm90_|cublas|wgmma|matmul|triton_gemm|__triton_gemm|dot", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy|transpose", re.I)),
    ("fusion", re.compile(r"fusion|loop_|input_|reduce|convert|broadcast|concatenate|slice|triton", re.I)),
)


def category(name: str, hlo_op: str = "") -> str:
    for cat, pat in _CATEGORIES:
        if pat.search(name) or (hlo_op and pat.search(hlo_op)):
            return cat
    return "other"


def _union(intervals):
    total, end = 0, None
    for s, e in sorted(intervals):
        if end is None or s > end:
            total += e - s
            end = e
        elif e > end:
            total += e - end
            end = e
    return total


def _open(path: str):
    from jax.profiler import ProfileData

    if path.endswith(".gz"):
        with gzip.open(path, "rb") as f:
            return ProfileData.from_serialized_xspace(f.read())
    return ProfileData.from_file(path)


def summarize(path: str, iterations: int = 1, top: int = 25) -> dict:
    """The summary as a dict (times in microseconds per iteration). Raises if the trace has no
    device kernels (a CPU-only trace, or a profiler that could not attach to the GPU)."""
    if iterations < 1:
        raise ValueError(f"iterations={iterations} must be >= 1")
    data = _open(path)
    events = []
    for plane in data.planes:
        if not plane.name.startswith("/device:"):
            continue
        for line in plane.lines:
            if "stream" not in line.name.lower():
                continue
            for ev in line.events:
                stats = {k: v for k, v in ev.stats}
                events.append((ev.name, float(ev.start_ns), float(ev.duration_ns), str(stats.get("hlo_op", ""))))
    if not events:
        raise ValueError(f"{path}: no device kernel events (planes: {[p.name for p in data.planes]})")
    first = min(s for _, s, _, _ in events)
    last = max(s + d for _, s, d, _ in events)
    busy = _union([(s, s + d) for _, s, d, _ in events])
    per_cat = collections.defaultdict(lambda: [0.0, 0])
    per_kernel = collections.defaultdict(lambda: [0.0, 0, ""])
    for name, _, d, op in events:
        c = per_cat[category(name, op)]
        c[0] += d
        c[1] += 1
        k = per_kernel[name]
        k[0] += d
        k[1] += 1
        k[2] = k[2] or op
    us = 1e-3 / iterations
    kernels = sorted(per_kernel.items(), key=lambda kv: -kv[1][0])
    return dict(
        trace=os.path.basename(path), iterations=iterations, kernels_per_iter=len(events) / iterations,
        span_us=(last - first) * us, busy_us=busy * us, idle_us=(last - first - busy) * us,
        categories={c: dict(us=v[0] * us, count=v[1] / iterations) for c, v in
                    sorted(per_cat.items(), key=lambda kv: -kv[1][0])},
        top=[dict(kernel=n[:120], hlo_op=v[2][:60], us=v[0] * us, count=v[1] / iterations,
                  category=category(n, v[2])) for n, v in kernels[:top]],
    )


def format_summary(s: dict) -> str:
    out = [f"trace {s['trace']}: per iteration {s['span_us'] / 1e3:.2f} ms span, {s['busy_us'] / 1e3:.2f} ms "
           f"kernels busy, {s['idle_us'] / 1e3:.2f} ms idle, {s['kernels_per_iter']:.0f} kernels"]
    out.append(f"{'category':10s} {'ms':>8s} {'share':>6s} {'kernels':>8s}")
    for c, v in s["categories"].items():
        out.append(f"{c:10s} {v['us'] / 1e3:8.3f} {v['us'] / max(s['busy_us'], 1e-9):6.1%} {v['count']:8.0f}")
    out.append(f"{'top kernels':70s} {'us':>9s} {'n':>5s}  hlo_op")
    for k in s["top"]:
        out.append(f"{k['kernel'][:70]:70s} {k['us']:9.1f} {k['count']:5.0f}  {k['hlo_op']}")
    return "\n".join(out)


def find_xplane(trace_dir: str) -> str:
    for root, _, files in os.walk(trace_dir):
        for f in files:
            if f.endswith(".xplane.pb"):
                return os.path.join(root, f)
    raise FileNotFoundError(f"no *.xplane.pb under {trace_dir}")


def profile(fn, args, iterations: int, out_dir: str | None = None, top: int = 25) -> dict:
    """Trace `iterations` synchronous calls of fn(*args) and summarize them; with out_dir, the
    gzipped xplane.pb and the summary JSON are written there (at most two files)."""
    import jax

    tmp = tempfile.mkdtemp(prefix="evla_trace_")
    jax.block_until_ready(fn(*args))
    jax.profiler.start_trace(tmp)
    try:
        for _ in range(iterations):
            jax.block_until_ready(fn(*args))
    finally:
        jax.profiler.stop_trace()
    path = find_xplane(tmp)
    s = summarize(path, iterations, top)
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        with open(path, "rb") as f, gzip.open(os.path.join(out_dir, "trace.xplane.pb.gz"), "wb") as g:
            g.write(f.read())
        with open(os.path.join(out_dir, "profile_summary.json"), "w") as f:
            json.dump(s, f, indent=1)
    return s


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace")
    p.add_argument("--iterations", type=int, default=1)
    p.add_argument("--top", type=int, default=25)
    a = p.parse_args(argv)
    print(format_summary(summarize(a.trace, a.iterations, a.top)))


if __name__ == "__main__":
    main()
