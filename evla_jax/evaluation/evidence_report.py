"""The evidence report from the episode log alone (evidence.py writes it): Table IV (ensemblers,
paired), Table III (generalization), the AdaHorizon threshold sweep (table + Pareto plot) and
Table IV at several checkpoints, each beside the paper's numbers.

Statistics: 95% Wilson intervals (report.wilson); AdaHorizon against each baseline by McNemar's
exact test: over the episodes both cells ran (the same episode key), b = AdaHorizon succeeded and
the baseline failed, c = the reverse; p = min(1, 2 * P[Binomial(b + c, 1/2) <= min(b, c)]), two
sided (p = 1 when b + c = 0). Cost: policy calls per episode (mean), actions executed per call
(all actions / all calls of the cell), wall seconds per episode (batch wall time / episodes in the
batch, mean over batches whose layout had already compiled in that process; all batches if none).
In a shared batch every cell steps in lockstep, so its wall column is the batch's, not the cell's.

Plain Python + NumPy; matplotlib (Agg) only to draw. Runs no rollouts.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from evla_jax.actions import registry
from evla_jax.evaluation.report import wilson, write_text

# paper Table IV (LIBERO-Spatial) and Table III (real arm, "Ours"), SPEC section 7
PAPER_IV = {n: registry.REGISTRY[n].paper_pct for n in registry.PAPER_NAMES}
PAPER_IV_NAMES = {n: registry.REGISTRY[n].label for n in registry.NAMES}
PAPER_III = {"in_distribution": 100.0, "ood_tasks": 90.0, "ood_environments": 67.5, "static_distractors": 80.0,
             "dynamic_distractors": 90.0}
REF = "adahorizon"


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p from the discordant counts (module docstring)."""
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact({b}, {c}): discordant counts are >= 0")
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def _pair_key(r: dict) -> tuple:
    return (r["suite"], r["task"], r["seed"], r["episode"])


def check_paired(records: Sequence[dict]) -> int:
    """Raise if one episode id (suite, task, seed, episode) carries different episode keys in two
    records (two cells that did not run the same episode); returns the number of episode ids."""
    seen: dict = {}
    for r in records:
        k = _pair_key(r)
        if seen.setdefault(k, r["key"]) != r["key"]:
            raise ValueError(f"episode {k} of cell {r['cell']} ({r['stage']}, {r['checkpoint']}) has key {r['key']}, "
                             f"another record of it {seen[k]}: the cells were not run on the same episodes")
    return len(seen)


def paired(records: Sequence[dict], a: str, b: str) -> dict:
    """McNemar of cell `a` against cell `b` over the episodes both ran."""
    sa = {_pair_key(r): r["success"] for r in records if r["cell"] == a}
    sb = {_pair_key(r): r["success"] for r in records if r["cell"] == b}
    both = sa.keys() & sb.keys()
    n10 = sum(1 for k in both if sa[k] and not sb[k])
    n01 = sum(1 for k in both if sb[k] and not sa[k])
    return {"pairs": len(both), "a_only": n10, "b_only": n01, "p": mcnemar_exact(n10, n01)}


def cell_stats(recs: Sequence[dict]) -> dict:
    k, n = sum(bool(r["success"]) for r in recs), len(recs)
    lo, hi = wilson(k, n)
    calls = sum(r["policy_calls"] for r in recs)
    warm = [r["wall_s"] for r in recs if r.get("warm")]
    wall = warm or [r["wall_s"] for r in recs]
    return {"success": k, "episodes": n, "rate": k / n if n else 0.0, "ci95": [lo, hi],
            "calls_per_episode": calls / n if n else 0.0,
            "actions_per_call": sum(r["steps"] for r in recs) / calls if calls else 0.0,
            "wall_s_per_episode": float(np.mean(wall)) if wall else 0.0,
            "steps_per_episode": sum(r["steps"] for r in recs) / n if n else 0.0}


def _pct(s: dict) -> str:
    lo, hi = s["ci95"]
    return f"{100 * s['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _p(p: float) -> str:
    return f"{p:.2g}" if p < 0.001 else f"{p:.3f}"


def checkpoints(records: Sequence[dict]) -> list[str]:
    """Checkpoint labels in step order ("step_<n>" sorts by n; others after, by name)."""
    labels = {r["checkpoint"] for r in records}

    def key(x):
        tail = x.rsplit("step_", 1)[-1]
        return (0, int(tail), x) if tail.isdigit() else (1, 0, x)

    return sorted(labels, key=key)


def table_iv(records: Sequence[dict], checkpoint: str) -> tuple[str, dict]:
    recs = [r for r in records if r["stage"] == "iv" and r["checkpoint"] == checkpoint]
    check_paired(recs)
    cells = [c for c in PAPER_IV if any(r["cell"] == c for r in recs)]
    rows, data = [], {}
    head = ("| ensembler | twin success % [95% Wilson] | n | McNemar p vs AdaHorizon (AdaHorizon-only / baseline-only "
            "wins) | policy calls / episode | actions / call | wall s / episode | paper % (LIBERO-Spatial) |")
    rows += [head, "|---|---|---|---|---|---|---|---|"]
    for c in cells:
        s = cell_stats([r for r in recs if r["cell"] == c])
        pt = None if c == REF else paired(recs, REF, c)
        data[c] = dict(s, paired=pt, paper=PAPER_IV[c])
        test = "(reference)" if pt is None else \
            f"{_p(pt['p'])} ({pt['a_only']} / {pt['b_only']} of {pt['pairs']} pairs)"
        rows.append(f"| {PAPER_IV_NAMES[c]} | {_pct(s)} | {s['episodes']} | {test} | {s['calls_per_episode']:.1f} | "
                    f"{s['actions_per_call']:.2f} | {s['wall_s_per_episode']:.2f} | {PAPER_IV[c]:.1f} |")
    return "\n".join(rows), data


def table_iii(records: Sequence[dict], checkpoint: str, cell: str = REF) -> tuple[str, dict]:
    """One ensembler (`cell`, AdaHorizon by default) per Table III suite; the in-distribution row
    from stage iii if it ran there, else Table IV's cell of the same ensembler (the same policy and
    seeds). For a cell other than AdaHorizon a column pairs it with AdaHorizon on the same episodes
    of stage iii (McNemar), where both ran."""
    data = {}
    for suite in PAPER_III:
        recs = [r for r in records if r["stage"] == "iii" and r["checkpoint"] == checkpoint and r["suite"] == suite
                and r["cell"] == cell]
        if not recs and suite == "in_distribution":
            recs = [r for r in records if r["stage"] == "iv" and r["checkpoint"] == checkpoint and r["cell"] == cell]
        if recs:
            data[suite] = dict(cell_stats(recs), paper=PAPER_III[suite])
            if cell != REF:
                pt = paired([r for r in records if r["stage"] == recs[0]["stage"] and r["checkpoint"] == checkpoint
                             and r["suite"] == suite], cell, REF)
                data[suite]["paired_vs_adahorizon"] = pt if pt["pairs"] else None
    base = data.get("in_distribution")
    vs = cell != REF
    rows = ["| suite | twin success % [95% Wilson] | n | twin Δ vs in-distribution (pp) | paper % | paper Δ (pp) |"
            + (" McNemar p vs AdaHorizon (this-only / AdaHorizon-only wins) |" if vs else ""),
            "|---|---|---|---|---|---|" + ("---|" if vs else "")]
    for suite, s in data.items():
        d = "" if base is None or suite == "in_distribution" else f"{100 * (s['rate'] - base['rate']):+.1f}"
        pd = "" if suite == "in_distribution" else f"{PAPER_III[suite] - PAPER_III['in_distribution']:+.1f}"
        row = f"| {suite} | {_pct(s)} | {s['episodes']} | {d} | {PAPER_III[suite]:.1f} | {pd} |"
        if vs:
            pt = s.get("paired_vs_adahorizon")
            row += (f" {_p(pt['p'])} ({pt['a_only']} / {pt['b_only']} of {pt['pairs']} pairs) |" if pt else " - |")
        rows.append(row)
    return "\n".join(rows), data


def iii_cells(records: Sequence[dict], checkpoint: str) -> list[str]:
    """The ensemblers stage iii ran at `checkpoint`, AdaHorizon first."""
    cells = {r["cell"] for r in records if r["stage"] == "iii" and r["checkpoint"] == checkpoint}
    return sorted(cells, key=lambda c: (c != REF, c))


def _sweep_points(records: Sequence[dict], checkpoint: str) -> list[dict]:
    recs = [r for r in records if r["stage"] == "thresholds" and r["checkpoint"] == checkpoint]
    by = defaultdict(list)
    for r in recs:
        by[r["cell"]].append(r)
    pts = []
    for cell, rs in by.items():
        p = rs[0]["params"]
        pts.append(dict(cell_stats(rs), cell=cell, **p, default=p == _default(),
                        calibrated="min_actions=" not in cell))  # the Calibrator's cell has no min_actions option
    return sorted(pts, key=lambda x: (x["min_actions"], x["replan_threshold"], x["threshold"]))


def _default() -> dict:
    from evla_jax.evaluation.evidence import PAPER_DEFAULT

    return dict(PAPER_DEFAULT)


def pareto_front(points: Sequence[dict]) -> list[dict]:
    """Points no other point beats on both axes (success up, policy calls down)."""
    out = []
    for p in points:
        beaten = any(q is not p and q["rate"] >= p["rate"] and q["calls_per_episode"] <= p["calls_per_episode"]
                     and (q["rate"] > p["rate"] or q["calls_per_episode"] < p["calls_per_episode"]) for q in points)
        if not beaten:
            out.append(p)
    return sorted(out, key=lambda p: p["calls_per_episode"])


def table_thresholds(records: Sequence[dict], checkpoint: str) -> tuple[str, list[dict]]:
    pts = _sweep_points(records, checkpoint)
    front = {id(p) for p in pareto_front(pts)}
    rows = ["| threshold | replan threshold | min actions | success % [95% Wilson] | n | policy calls / episode | "
            "actions / call | Pareto | note |", "|---|---|---|---|---|---|---|---|---|"]
    for p in pts:
        note = "paper default" if p["default"] else ("Calibrator's pick" if p["calibrated"] else "")
        rows.append(f"| {p['threshold']:g} | {p['replan_threshold']:g} | {p['min_actions']} | {_pct(p)} | "
                    f"{p['episodes']} | {p['calls_per_episode']:.1f} | {p['actions_per_call']:.2f} | "
                    f"{'yes' if id(p) in front else ''} | {note} |")
        p["pareto"] = id(p) in front
    return "\n".join(rows), pts


def plot_pareto(points: Sequence[dict], path: str, title: str = "", others: dict | None = None) -> str | None:
    """Success against policy calls per episode, one marker per grid point (marker: min_actions),
    the Pareto front as a line, the paper's default and the Calibrator's pick marked. `others`
    (ensembler -> cell_stats, e.g. Table IV's cells of the same checkpoint) are drawn in grey
    beside the grid, as reference points: the same policy on other episodes of the evaluation seeds."""
    if not points:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from evla_jax.evaluation.report import _atomic

    fig, ax = plt.subplots(figsize=(7, 4.6))
    markers = {m: s for m, s in zip(sorted({p["min_actions"] for p in points}), "os^vDP")}
    for p in points:
        x, y = p["calls_per_episode"], 100 * p["rate"]
        lo, hi = 100 * p["ci95"][0], 100 * p["ci95"][1]
        ax.errorbar([x], [y], yerr=[[y - lo], [hi - y]], fmt=markers[p["min_actions"]], color="tab:blue",
                    ms=5, capsize=2, alpha=0.7)
        ax.annotate(f"{p['threshold']:g}/{p['replan_threshold']:g}", (x, y), fontsize=6, xytext=(3, 2),
                    textcoords="offset points")
    front = pareto_front(points)
    ax.plot([p["calls_per_episode"] for p in front], [100 * p["rate"] for p in front], "-", color="tab:gray",
            lw=1, label="Pareto front")
    for p in points:
        if p["default"]:
            ax.plot(p["calls_per_episode"], 100 * p["rate"], "*", ms=16, mfc="none", mec="tab:red", mew=1.5,
                    label="paper default (0.03 / 0.06 / 4)")
        if p["calibrated"]:
            ax.plot(p["calls_per_episode"], 100 * p["rate"], "D", ms=11, mfc="none", mec="tab:green", mew=1.5,
                    label=f"Calibrator ({p['threshold']:g} / {p['replan_threshold']:g} / 4)")
    for c, st in (others or {}).items():
        x, y = st["calls_per_episode"], 100 * st["rate"]
        lo, hi = 100 * st["ci95"][0], 100 * st["ci95"][1]
        ax.errorbar([x], [y], yerr=[[y - lo], [hi - y]], fmt="x", color="0.45", ms=6, capsize=2)
        ax.annotate(c, (x, y), fontsize=6, color="0.3",
                    xytext=(4, -8), textcoords="offset points")
    if others:
        ax.plot([], [], "x", color="0.45", label="Table IV cells (same policy; their own episodes)")
    for m, s in markers.items():
        ax.plot([], [], s, color="tab:blue", label=f"min_actions {m}")
    ax.set_xlabel("policy calls per episode (mean)")
    ax.set_ylabel("success % (95% Wilson)")
    ax.set_title(title or "AdaHorizon: threshold / replan threshold grid", fontsize=9)
    ax.legend(fontsize=7)
    _atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight"))
    plt.close(fig)
    return path


def table_quality(records: Sequence[dict]) -> tuple[str, dict]:
    """Table IV success per checkpoint (rows), with AdaHorizon's margin over the best baseline."""
    ck = [c for c in checkpoints(records) if any(r["stage"] == "iv" and r["checkpoint"] == c for r in records)]
    data = {c: table_iv(records, c)[1] for c in ck}
    cells = [c for c in PAPER_IV if any(c in d for d in data.values())]
    names = " | ".join(PAPER_IV_NAMES[c] for c in cells)
    rows = [f"| checkpoint | {names} | AdaHorizon − best baseline (pp), p |",
            "|---" * (len(cells) + 2) + "|"]
    for c, d in data.items():
        cols = [f"{_pct(d[x])} (n={d[x]['episodes']})" if x in d else "-" for x in cells]
        margin = ""
        base = [x for x in d if x != REF]
        if REF in d and base:
            best = max(base, key=lambda x: d[x]["rate"])
            margin = f"{100 * (d[REF]['rate'] - d[best]['rate']):+.1f} vs {best}, p={_p(d[best]['paired']['p'])}"
        rows.append(f"| {c} | " + " | ".join(cols) + f" | {margin} |")
    return "\n".join(rows), data



def table_iv_all(records: Sequence[dict], checkpoint: str) -> tuple[str, dict]:
    """Every Table IV cell, the variants too (issue 40), each paired with Cont-L1, ACT and
    AdaHorizon (McNemar over the episodes both ran), cost beside it; then successes per task.
    ("", {}) when the log holds the paper's six cells only (table_iv shows those)."""
    recs = [r for r in records if r["stage"] == "iv" and r["checkpoint"] == checkpoint]
    cells = list(dict.fromkeys(r["cell"] for r in recs))
    if all(c in PAPER_IV for c in cells):
        return "", {}
    cells.sort(key=lambda c: (c not in PAPER_IV, list(PAPER_IV).index(c) if c in PAPER_IV else 0))
    by = {c: [r for r in recs if r["cell"] == c] for c in cells}
    name = {c: by[c][0].get("label") or PAPER_IV_NAMES.get(c, c) for c in cells}

    def vs(c, other):
        if other not in by or other == c:
            return None, "—"
        pt = paired(recs, c, other)
        return pt, f"{_p(pt['p'])} ({pt['a_only']} / {pt['b_only']})"

    rows = ["| ensembler | success % [95% Wilson] | n | vs Cont-L1: p (this-only / Cont-only wins) | vs ACT: p "
            "(this-only / ACT-only) | vs AdaHorizon: p (this-only / AdaHorizon-only) | policy calls / episode | "
            "actions / call |", "|---|---|---|---|---|---|---|---|"]
    data = {}
    for c in cells:
        st = cell_stats(by[c])
        (pc, tc), (pa, ta), (pr, tr) = vs(c, "cont"), vs(c, "act_temporal"), vs(c, REF)
        data[c] = dict(st, label=name[c], vs_cont=pc, vs_act=pa, vs_adahorizon=pr)
        rows.append(f"| {name[c]} | {_pct(st)} | {st['episodes']} | {tc} | {ta} | {tr} | "
                    f"{st['calls_per_episode']:.1f} | {st['actions_per_call']:.2f} |")
    tasks = list(dict.fromkeys(r["task"] for r in recs))
    rows += ["", "Successes per task (of the episodes each cell ran there):", "",
             "| task | " + " | ".join(name[c] for c in cells) + " |", "|---" * (len(cells) + 1) + "|"]
    for t in tasks:
        cols = []
        for c in cells:
            rt = [r for r in by[c] if r["task"] == t]
            cols.append(f"{sum(bool(r['success']) for r in rt)} / {len(rt)}")
            data[c].setdefault("per_task", {})[t] = [sum(bool(r["success"]) for r in rt), len(rt)]
        rows.append(f"| {t} | " + " | ".join(cols) + " |")
    return "\n".join(rows), data


def make_report(records: Sequence[dict], out_dir: str, final: str | None = None, meta: dict | None = None) -> dict:
    """Write out_dir/report.md and out_dir/pareto.png from `records`; return the numbers."""
    if not records:
        raise ValueError(f"no complete episode records for a report in {out_dir}")
    final = final or checkpoints([r for r in records if r["stage"] != "calibrate"] or records)[-1]
    check_paired([r for r in records if r["stage"] != "calibrate"])  # every stage, checkpoint: one key per episode id
    md = [f"# Evidence in the twin: checkpoint {final}", ""]
    if meta:
        md += [f"- {k}: {v}" for k, v in meta.items()] + [""]
    iv, iv_d = table_iv(records, final)
    iii, iii_d = table_iii(records, final)
    iii_more = {c: table_iii(records, final, c) for c in iii_cells(records, final) if c != REF}
    thr, pts = table_thresholds(records, final)
    q, q_d = table_quality(records)
    md += ["## Table IV: ensemblers, in-distribution suite (paired episodes)", "", iv if iv_d else "(not run)", ""]
    iv_all, iv_all_d = table_iv_all(records, final)
    if iv_all_d:
        md += ["## Table IV with the variants (issue 40), paired with Cont-L1, ACT and AdaHorizon", "", iv_all, ""]
    md += ["## Table III: generalization (AdaHorizon)", "", iii if iii_d else "(not run)", ""]
    for c, (t, _) in iii_more.items():
        lab = next((r.get("label") for r in records if r["cell"] == c and r.get("label")), None)
        md += [f"## Table III with {PAPER_IV_NAMES.get(c) or lab or c}", "", t, ""]
    md += ["## AdaHorizon thresholds", "", thr if pts else "(not run)", ""]
    png = plot_pareto(pts, os.path.join(out_dir, "pareto.png"), f"AdaHorizon grid, {final}",
                      others={c: d for c, d in iv_d.items() if c != REF}) if pts else None
    if png:
        md += ["![Pareto: success against policy calls](pareto.png)", ""]
    md += ["## Table IV at several checkpoints", "", q if len(q_d) > 1 else "(one checkpoint only)", ""]
    text = "\n".join(md)
    os.chmod(write_text(os.path.join(out_dir, "report.md"), text), 0o644)
    if png:
        os.chmod(png, 0o644)
    return {"checkpoint": final, "iv": iv_d, "iv_all": iv_all_d, "iii": iii_d,
            "iii_by_ensembler": {c: d for c, (_, d) in iii_more.items()},
            "thresholds": pts, "quality": q_d, "markdown": text, "pareto_png": png}
