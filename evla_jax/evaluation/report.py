"""Reports of a sweep, under one run folder:

  episodes.json        every episode's outcome (one record each) + the sweep's settings
  results.md           success rate per suite x cell and per task x cell, 95% Wilson intervals
  plots/success_vs_threshold.png   AdaHorizon grid (one line per suite), with intervals
  plots/horizon_hist.png           executed horizons of every query, per cell
  plots/mad_over_time.png          mean MAD of each query's chunk over time, sample episodes
  videos/*.gif                     sample episodes (Pillow; 10 frames/s = the control rate)

Every file is written to a temporary name in its folder and renamed. matplotlib is imported only
to draw (plots are skipped with a note if it is missing). This file runs no rollouts.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections import defaultdict

import numpy as np

from evla_jax import atomic

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n ((0, 1) for n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"wilson({k}, {n}): need 0 <= successes <= episodes")
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if k == 0 else lo), (1.0 if k == n else hi)  # exact at the ends (no rounding)


def _rate(recs: list[dict]) -> dict:
    k, n = sum(r["success"] for r in recs), len(recs)
    lo, hi = wilson(k, n)
    return {"success": k, "episodes": n, "rate": k / n if n else 0.0, "ci95": [lo, hi]}


def summarize(records: list[dict], by: tuple[str, ...] = ("suite", "cell")) -> dict[str, dict]:
    """"a/b" (the `by` fields joined) -> {"success", "episodes", "rate", "ci95"}."""
    groups = defaultdict(list)
    for r in records:
        groups["/".join(str(r[k]) for k in by)].append(r)
    return {k: _rate(v) for k, v in groups.items()}


def _fmt(s: dict) -> str:
    lo, hi = s["ci95"]
    return f"{100 * s['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={s['episodes']})"


def _ordered(records, key):
    seen = []
    for r in records:
        if r[key] not in seen:
            seen.append(r[key])
    return seen


def markdown(records: list[dict]) -> str:
    """Success rates in % with 95% Wilson intervals: per suite x cell, then per task x cell."""
    if not records:
        return "(no episodes)"
    cells, suites = _ordered(records, "cell"), _ordered(records, "suite")
    tab = summarize(records)
    lines = ["Success rate % [95% Wilson interval] (episodes)", "",
             "| suite | " + " | ".join(cells) + " |", "|---" * (len(cells) + 1) + "|"]
    for s in suites:
        lines.append(f"| {s} | " + " | ".join(_fmt(tab[f"{s}/{c}"]) if f"{s}/{c}" in tab else "-" for c in cells) + " |")
    per_task = summarize(records, ("suite", "task", "cell"))
    for s in suites:
        tasks = _ordered([r for r in records if r["suite"] == s], "task")
        lines += ["", f"**{s}** per task", "", "| task | " + " | ".join(cells) + " |", "|---" * (len(cells) + 1) + "|"]
        for t in tasks:
            row = [_fmt(per_task[f"{s}/{t}/{c}"]) if f"{s}/{t}/{c}" in per_task else "-" for c in cells]
            lines.append(f"| {t} | " + " | ".join(row) + " |")
    return "\n".join(lines)


_atomic = atomic.write_file  # a temporary file in the folder, then renamed


def write_text(path: str, text: str) -> str:
    def w(tmp):
        with open(tmp, "w") as f:
            f.write(text)
    return _atomic(path, w)


def write_gif(path: str, frames: np.ndarray, fps: int = 10) -> str:
    """"T H W 3" uint8 frames -> an animated gif (Pillow)."""
    from PIL import Image

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"gif frames must be uint8 'T H W 3' with T >= 1, got {frames.dtype} {frames.shape}")
    imgs = [Image.fromarray(f) for f in frames]
    return _atomic(path, lambda tmp: imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:],
                                                  duration=int(1000 / fps), loop=0))


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.@=-]+", "_", s)


def plot_all(result, plots_dir: str) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    out = []

    def save(fig, name):
        path = os.path.join(plots_dir, name)
        _atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
        plt.close(fig)
        out.append(path)

    grid = [r for r in result.records if r["ensembler"] == "adahorizon" and r["threshold"] is not None]
    if grid:
        fig, ax = plt.subplots(figsize=(6, 4))
        for s in _ordered(grid, "suite"):
            tab = defaultdict(list)
            for r in grid:
                if r["suite"] == s:
                    tab[r["threshold"]].append(r)
            xs = sorted(tab)
            st = [_rate(tab[x]) for x in xs]
            y = np.array([100 * v["rate"] for v in st])
            lo = y - np.array([100 * v["ci95"][0] for v in st])
            hi = np.array([100 * v["ci95"][1] for v in st]) - y
            ax.errorbar(xs, y, yerr=[lo, hi], marker="o", capsize=3, label=s)
        ths = [r["threshold"] for r in grid]
        if min(ths) > 0 and max(ths) / min(ths) > 10:
            ax.set_xscale("log")
        ax.set_xlabel("AdaHorizon threshold (MAD, action units)")
        ax.set_ylabel("success rate % (95% Wilson)")
        ax.legend()
        save(fig, "success_vs_threshold.png")
    if result.horizons:
        labels = list(result.horizons)
        K = len(next(iter(result.horizons.values())))
        fig, ax = plt.subplots(figsize=(7, 4))
        width = 0.8 / max(len(labels), 1)
        for i, lab in enumerate(labels):
            c = result.horizons[lab]
            frac = c / max(c.sum(), 1)
            ax.bar(np.arange(1, K + 1) + (i - (len(labels) - 1) / 2) * width, frac, width, label=lab)
        ax.set_xlabel("executed horizon (actions per query)")
        ax.set_ylabel("fraction of queries")
        ax.set_xticks(range(1, K + 1))
        ax.legend(fontsize=7)
        save(fig, "horizon_hist.png")
    if result.mad_traces:
        fig, ax = plt.subplots(figsize=(7, 4))
        for tr in result.mad_traces:
            style = "-" if tr["success"] else "--"
            ax.plot(tr["t"], tr["mad"], style, marker=".", label=f"{tr['cell']} ep{tr['episode']}")
        thr = sorted({tr["threshold"] for tr in result.mad_traces if tr["threshold"] is not None})
        for t in thr:
            ax.axhline(t, color="gray", lw=0.5)
        ax.set_xlabel("control step of the query")
        ax.set_ylabel("mean MAD of the chunk (|cont - disc|)")
        ax.set_title(f"{result.mad_traces[0]['suite']}/{result.mad_traces[0]['task']} (dashed: failed)")
        ax.legend(fontsize=6, ncol=2)
        save(fig, "mad_over_time.png")
    return out


def write_report(out_dir: str, result, name: str | None = None) -> str:
    """Write every report of `result` (a sweep.SweepResult) to out_dir/<name>; returns that folder."""
    name = name or time.strftime("eval_%Y%m%d_%H%M%S")
    run_dir = os.path.join(os.path.abspath(out_dir), name)
    os.makedirs(run_dir, exist_ok=True)
    doc = {"meta": result.meta, "summary": summarize(result.records),
           "horizon_counts": {k: v.tolist() for k, v in result.horizons.items()},
           "mad_traces": result.mad_traces, "episodes": result.records}
    write_text(os.path.join(run_dir, "episodes.json"), json.dumps(doc, indent=1))
    write_text(os.path.join(run_dir, "results.md"), f"# {name}\n\n{json.dumps(result.meta)}\n\n" + markdown(result.records) + "\n")
    plot_all(result, os.path.join(run_dir, "plots"))
    for v in result.videos:
        tag = "ok" if v["success"] else "fail"
        fname = _slug(f"{v['suite']}_{v['task']}_{v['cell']}_ep{v['episode']}_{tag}") + ".gif"
        write_gif(os.path.join(run_dir, "videos", fname), v["frames"])
    return run_dir
