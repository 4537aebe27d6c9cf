"""Where the policy fails, and whether its two heads disagree there (issue 40's fall-short clause),
from the logs experiments/adahorizon/adahorizon_diagnosis.py already wrote; it runs no policy and
no simulator.

  nice -n 19 python experiments/adahorizon/failure_disagreement.py            # the three logs of docs/evidence.md 3.3

What a log holds (one JSON line per episode and role): task, episode, seed, success, steps, queries,
and for the EXAMINED ensembler only, one record per CUT (a query whose horizon h < K): its step t,
h, the normalized pose MAD at step h of the chunk (mean over the 6 pose dims of |cont - disc| /
((q99 - q01) / 2), the checkpoint's statistics, computed by the diagnosis), the gripper's |cont -
disc| there, and whether the heads were on opposite sides of 0.5. A query that was not a cut is
not logged; it is rebuilt here from the control loop (the first query at t = 0, the next at t + h,
h = K where no cut is logged), and the count is checked against the logged `queries`. At such a
query the rule's MAD stayed under its threshold at every step from min_actions on (normalized pose
MAD < threshold and gripper difference <= 0.5 for `adahorizon_norm`; RAW 7-dim MAD < threshold for
the paper's `adahorizon`), and its value is not in the log: the per-query score d below is the
logged value at a cut and 0 at any other query (a censored score; a tie at the bottom).

Per episode: the cut rate (cuts / queries: how often the heads disagree past the rule's threshold
inside a chunk), the mean and the max of d over queries, the mean of d over its cuts only, the
mean gripper difference at cuts, and the same over the first --early_steps steps (the phase in
which every successful episode of these logs ends) and over the last --last_k queries (failures
are timeouts: the queries before the episode ran out). Then per outcome, per task, per phase bin of
t, and the AUROC of each per-episode number for "this episode fails" (positives = failures; 0.5 =
no information), with a bootstrap interval over episodes; also for "the compared ensembler fails
on the same episode key" (its own chunks are not logged). The gripper's open/closed phase is not
derivable: the log keeps gripper differences, not values.

Appends (date, command, machine, per-log numbers, the tables) to
experiments/adahorizon/results/failure_disagreement_cpu.json. Measures only; asserts nothing.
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
from collections import defaultdict

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RESULTS = os.path.join(ROOT, "experiments", "adahorizon", "results")
LOGS = {"paper adahorizon (raw, disc) vs AR": "adahorizon_diagnosis_cuts_cpu.jsonl.gz",
        "adahorizon_norm (disc) vs AR": "adahorizon_diagnosis_cuts_norm_cpu.jsonl.gz",
        "adahorizon_norm:source=cont vs Cont-L1": "adahorizon_diagnosis_cuts_normcont_cpu.jsonl.gz"}
STATS = ("cut_rate", "d_mean", "d_max", "d_mean_cuts", "grip_mean_cuts", "early_cut_rate", "early_d_mean",
         "early_d_max", "early_grip_mean_cuts", "last_cut_rate", "last_d_mean")


def auroc(scores, labels) -> float:
    """P(score of a positive > score of a negative) + 0.5 P(tie): the Mann-Whitney U over
    n_pos * n_neg, from average ranks (ties share their rank). NaN where a class is empty."""
    s = np.asarray(scores, np.float64)
    y = np.asarray(labels, bool)
    if s.shape != y.shape or s.ndim != 1:
        raise ValueError(f"scores {s.shape} and labels {y.shape} must be 1-D of one length")
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), np.float64)
    sorted_s = s[order]
    i = 0
    while i < len(s):  # average rank (1-based) over each run of ties
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    u = ranks[y].sum() - n1 * (n1 + 1) / 2
    return float(u / (n1 * n0))


def auroc_interval(scores, labels, n_boot=2000, seed=0):
    """95% percentile bootstrap interval of auroc over resampled episodes (both classes kept)."""
    s, y = np.asarray(scores, np.float64), np.asarray(labels, bool)
    rng = np.random.default_rng(seed)
    pos, neg = np.nonzero(y)[0], np.nonzero(~y)[0]
    if len(pos) == 0 or len(neg) == 0:
        return [float("nan"), float("nan")]
    vals = []
    for _ in range(n_boot):  # stratified: each class resampled within itself
        idx = np.concatenate([rng.choice(pos, len(pos)), rng.choice(neg, len(neg))])
        vals.append(auroc(s[idx], y[idx]))
    return [round(float(np.percentile(vals, 2.5)), 3), round(float(np.percentile(vals, 97.5)), 3)]


def queries(row, chunk_len=8):
    """Every query of one examined episode, rebuilt: [{t, h, cut, d, grip, grip_opposite}], d and
    grip None where the query was not a cut. Raises if the rebuilt count is not the logged one."""
    cuts = {c["t"]: c for c in row["cuts"]}
    out, t = [], 0
    while t < row["steps"]:
        c = cuts.pop(t, None)
        h = c["horizon"] if c else chunk_len
        out.append({"t": t, "h": h, "cut": c is not None, "d": c["norm_pose_mad"] if c else None,
                    "grip": c["grip_diff"] if c else None, "grip_opposite": bool(c and c["grip_disagree"])})
        t += h
    if len(out) != row["queries"] or cuts:
        raise ValueError(f"{row['task']} episode {row['episode']}: rebuilt {len(out)} queries (logged "
                         f"{row['queries']}), cuts off the schedule at t = {sorted(cuts)}: not a diagnosis log "
                         f"of chunk length {chunk_len}? pass --chunk_len")
    return out


def _mean(xs):
    return float(np.mean(xs)) if len(xs) else float("nan")


def episode_stats(qs, early_steps, last_k):
    """The per-episode numbers (module docstring) from queries(); d = 0 at a query not cut."""
    d = [q["d"] if q["cut"] else 0.0 for q in qs]
    cut = [float(q["cut"]) for q in qs]
    early = [i for i, q in enumerate(qs) if q["t"] < early_steps]
    last = list(range(len(qs)))[-last_k:]
    return {"queries": len(qs), "cuts": int(sum(cut)), "cut_rate": _mean(cut), "d_mean": _mean(d),
            "d_max": max(d), "d_mean_cuts": _mean([q["d"] for q in qs if q["cut"]]),
            "grip_mean_cuts": _mean([q["grip"] for q in qs if q["cut"]]),
            "grip_opposite_rate": _mean([float(q["grip_opposite"]) for q in qs]),
            "early_cut_rate": _mean([cut[i] for i in early]), "early_d_mean": _mean([d[i] for i in early]),
            "early_d_max": max([d[i] for i in early], default=float("nan")),
            "early_grip_mean_cuts": _mean([qs[i]["grip"] for i in early if qs[i]["cut"]]),
            "last_cut_rate": _mean([cut[i] for i in last]), "last_d_mean": _mean([d[i] for i in last])}


def _r(x, nd=4):
    return None if np.isnan(x) else round(float(x), nd)


def _agg(eps, key):
    v = [e[key] for e in eps if not np.isnan(e[key])]
    return round(float(np.mean(v)), 4) if v else None


def analyse(rows, chunk_len=8, early_steps=24, last_k=3, bins=(0, 24, 48, 80), n_boot=2000):
    """The numbers of one log: per outcome, per task, per phase bin, AUROCs."""
    ex = [r for r in rows if r["role"] == "examined"]
    cmp_ = {(r["task"], r["episode"]): r["success"] for r in rows if r["role"] == "compare"}
    eps, all_q = [], []
    for r in ex:
        qs = queries(r, chunk_len)
        e = dict(episode_stats(qs, early_steps, last_k), task=r["task"], episode=r["episode"], success=r["success"],
                 steps=r["steps"], compare_success=cmp_.get((r["task"], r["episode"])))
        eps.append(e)
        all_q += [dict(q, success=r["success"]) for q in qs]
    keys = ("queries", "cut_rate", "d_mean", "d_max", "d_mean_cuts", "grip_mean_cuts", "grip_opposite_rate",
            "early_grip_mean_cuts", "early_cut_rate", "early_d_mean", "last_cut_rate", "last_d_mean")
    outcome = {}
    for name, sel in (("failed", [e for e in eps if not e["success"]]), ("successful", [e for e in eps if e["success"]])):
        outcome[name] = dict({"episodes": len(sel), "steps": _agg(sel, "steps")}, **{k: _agg(sel, k) for k in keys})
    task = {}
    for t in dict.fromkeys(e["task"] for e in eps):
        sel = [e for e in eps if e["task"] == t]
        task[t] = {"episodes": len(sel), "success": sum(e["success"] for e in sel),
                   "compare_success": sum(bool(e["compare_success"]) for e in sel),
                   **{f"{k}_{o}": _agg([e for e in sel if e["success"] == (o == "successful")], k)
                      for k in ("cut_rate", "d_mean", "d_mean_cuts") for o in ("failed", "successful")}}
    edges = list(bins) + [10 ** 9]
    phase = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        label = f"t {lo}-{hi - 1}" if hi < 10 ** 9 else f"t >= {lo}"
        phase[label] = {}
        for o in ("failed", "successful"):
            qs = [q for q in all_q if lo <= q["t"] < hi and q["success"] == (o == "successful")]
            phase[label][o] = {"queries": len(qs), "cut_rate": round(_mean([float(q["cut"]) for q in qs]), 4)
                               if qs else None,
                               "d_mean": round(_mean([q["d"] if q["cut"] else 0.0 for q in qs]), 4) if qs else None,
                               "grip_mean_cuts": _r(_mean([q["grip"] for q in qs if q["cut"]])),
                               "grip_opposite_rate": _r(_mean([float(q["grip_opposite"]) for q in qs]))}
    fail = np.array([not e["success"] for e in eps])
    cfail = np.array([e["compare_success"] is False for e in eps])
    au = {}
    for k in STATS:
        s = np.array([e[k] for e in eps], np.float64)
        ok = ~np.isnan(s)  # d_mean_cuts / grip_mean_cuts: no cut, no value
        au[k] = {"episodes": int(ok.sum()), "auroc_fail": round(auroc(s[ok], fail[ok]), 3),
                 "ci_fail": auroc_interval(s[ok], fail[ok], n_boot),
                 "auroc_compare_fail": round(auroc(s[ok], cfail[ok]), 3) if cmp_ else None,
                 "ci_compare_fail": auroc_interval(s[ok], cfail[ok], n_boot) if cmp_ else None}
    qd = np.array([q["d"] if q["cut"] else 0.0 for q in all_q])
    au["per_query_d"] = {"queries": len(all_q), "auroc_fail": round(auroc(qd, [not q["success"] for q in all_q]), 3),
                         "ci_fail": None, "auroc_compare_fail": None,
                         "ci_compare_fail": None}
    return {"episodes": len(eps), "failures": int(fail.sum()), "compare_failures": int(cfail.sum()),
            "outcome": outcome, "task": task, "phase": phase, "auroc": au, "per_episode": eps}


def _f(x, nd=3):
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.{nd}f}"


def tables(name, a, early_steps, last_k):
    o = a["outcome"]
    lines = [f"### {name}: {a['episodes']} episodes, {a['failures']} failed (compared ensembler: "
             f"{a['compare_failures']} failed on the same keys)", "",
             f"| outcome | episodes | steps | queries | cut rate | d mean / max (per query) | d at cuts | "
             f"gripper diff at cuts (first {early_steps} steps) | first {early_steps} steps: cut rate, d | "
             f"last {last_k} queries: cut rate, d |", "|---|---|---|---|---|---|---|---|---|---|"]
    for k in ("failed", "successful"):
        s = o[k]
        lines.append(f"| {k} | {s['episodes']} | {_f(s['steps'], 1)} | {_f(s['queries'], 1)} | {_f(s['cut_rate'], 2)} | "
                     f"{_f(s['d_mean'])} / {_f(s['d_max'])} | {_f(s['d_mean_cuts'])} | {_f(s['grip_mean_cuts'])} "
                     f"({_f(s['early_grip_mean_cuts'])}) | "
                     f"{_f(s['early_cut_rate'], 2)}, {_f(s['early_d_mean'])} | {_f(s['last_cut_rate'], 2)}, "
                     f"{_f(s['last_d_mean'])} |")
    lines += ["", "| task | success (compared) of 8 | cut rate failed / successful | d mean failed / successful | "
              "d at cuts failed / successful |", "|---|---|---|---|---|"]
    for t, s in a["task"].items():
        lines.append(f"| {t} | {s['success']} ({s['compare_success']}) | {_f(s['cut_rate_failed'], 2)} / "
                     f"{_f(s['cut_rate_successful'], 2)} | {_f(s['d_mean_failed'])} / {_f(s['d_mean_successful'])} | "
                     f"{_f(s['d_mean_cuts_failed'])} / {_f(s['d_mean_cuts_successful'])} |")
    lines += ["", "| phase (query step t) | failed: queries, cut rate, d, gripper diff at cuts, opposite sides / query | "
              "successful: the same |", "|---|---|---|"]
    for p, s in a["phase"].items():
        f_, g = s["failed"], s["successful"]
        cell = lambda x: (f"{x['queries']}, {_f(x['cut_rate'], 2)}, {_f(x['d_mean'])}, {_f(x['grip_mean_cuts'])}, "  # noqa: E731
                          f"{_f(x['grip_opposite_rate'], 2)}")
        lines.append(f"| {p} | {cell(f_)} | {cell(g)} |")
    lines += ["", "| per-episode number | AUROC for 'fails' [95% bootstrap] | AUROC for 'the compared one fails' |",
              "|---|---|---|"]
    for k, s in a["auroc"].items():
        ci = f" [{_f(s['ci_fail'][0])}, {_f(s['ci_fail'][1])}]" if s["ci_fail"] else " (queries pooled)"
        cc = f" [{_f(s['ci_compare_fail'][0])}, {_f(s['ci_compare_fail'][1])}]" if s["ci_compare_fail"] else ""
        lines.append(f"| {k} (n = {s.get('episodes', s.get('queries'))}) | {_f(s['auroc_fail'])}{ci} | "
                     f"{_f(s['auroc_compare_fail'])}{cc} |")
    return "\n".join(lines)


def _atomic_json(path, obj):
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".fd_", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--logs", default=None, help="comma-separated NAME=PATH (default: the three logs of evidence.md 3.3)")
    p.add_argument("--chunk_len", type=int, default=8)
    p.add_argument("--early_steps", type=int, default=24, help="the early phase: queries with t below this")
    p.add_argument("--last_k", type=int, default=3, help="the last K queries of an episode")
    p.add_argument("--bins", default="0,24,48,80", help="phase bins of the query step t (left edges)")
    p.add_argument("--n_boot", type=int, default=2000)
    p.add_argument("--out", default=os.path.join(RESULTS, "failure_disagreement_cpu.json"))
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    logs = (dict(x.split("=", 1) for x in a.logs.split(",")) if a.logs
            else {k: os.path.join(RESULTS, v) for k, v in LOGS.items()})
    bins = tuple(int(x) for x in a.bins.split(","))
    rec = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "command": "python experiments/adahorizon/failure_disagreement.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "host": py_platform.node(), "cpus": os.cpu_count(), "early_steps": a.early_steps, "last_k": a.last_k,
           "bins": bins, "logs": {}, "tables": {}}
    for name, path in logs.items():
        with gzip.open(path, "rt") as f:
            rows = [json.loads(line) for line in f]
        res = analyse(rows, a.chunk_len, a.early_steps, a.last_k, bins, a.n_boot)
        text = tables(name, res, a.early_steps, a.last_k)
        print(text + "\n", flush=True)
        rec["logs"][name] = dict(res, path=os.path.relpath(path, ROOT))
        rec["tables"][name] = text
    if not a.no_write:
        hist = json.load(open(a.out)) if os.path.exists(a.out) else []
        _atomic_json(a.out, hist + [rec])
        print(f"appended to {a.out}")
    return rec


if __name__ == "__main__":
    main()
