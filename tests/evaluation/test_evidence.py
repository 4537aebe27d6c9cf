"""The evidence harness (evaluation/evidence.py, evidence_report.py, benchmarks/evidence.py):
its statistics against scipy and hand cases, paired seeds in every cell, resume after a torn or
partial log, the report's numbers from a hand-made log, and one run of the script end to end on
a random-weight checkpoint (MuJoCo C)."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest
from scipy import stats

from evla_jax.evaluation import evidence as ev
from evla_jax.evaluation import evidence_report as er
from evla_jax.evaluation import policy as P
from evla_jax.evaluation import rollout
from evla_jax.evaluation.report import wilson

TASK = "open_drawer"  # task 10 of suite "real" (suite index 0)


def hand_key(seed, suite_index, task_index, episode):
    f = jax.random.fold_in
    k = f(f(f(jax.random.key(seed), suite_index), task_index), int(episode))
    return np.asarray(jax.random.key_data(k)).tolist()


# ------------------------------------------------------------------------------ statistics

def test_wilson_and_mcnemar_against_scipy_and_hand_cases():
    for k, n in [(0, 6), (1, 7), (8, 10), (96, 100), (480, 500), (500, 500)]:
        ci = stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
        np.testing.assert_allclose(wilson(k, n), (ci.low, ci.high), atol=1e-9)
    assert wilson(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)  # textbook value
    # McNemar exact: two-sided binomial on the discordant pairs
    assert er.mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert er.mcnemar_exact(9, 1) == pytest.approx(2 * (1 + 10) / 1024)
    assert er.mcnemar_exact(3, 3) == 1.0 and er.mcnemar_exact(0, 0) == 1.0
    for b, c in [(0, 1), (2, 7), (10, 4), (25, 40), (60, 61)]:
        assert er.mcnemar_exact(b, c) == pytest.approx(stats.binomtest(min(b, c), b + c, 0.5).pvalue, rel=1e-12)
    with pytest.raises(ValueError, match=">= 0"):
        er.mcnemar_exact(-1, 2)


# ------------------------------------------------------------------------------ pairing

@pytest.mark.parametrize("shared", [True, False], ids=["shared_batch", "batch_per_cell"])
def test_every_cell_runs_the_same_episodes(monkeypatch, tmp_path, shared):
    """What run_batch is handed: per (seed, episode), the same episode key in every cell, and that
    key is the documented chain of the evaluation seed. Fails if any one cell's seeds differ."""
    seen = []  # (cell label, seed-independent row keys)
    real = rollout.run_batch

    def spy(backend, policy, groups, task, task_id, keys, **kw):
        seen.append(([g.ensembler.name for g in groups for _ in range(g.size)], np.asarray(jax.random.key_data(keys))))
        return real(backend, policy, groups, task, task_id, keys, **kw)

    monkeypatch.setattr(rollout, "run_batch", spy)
    cells = ev.sweep.make_cells(["ar", "adahorizon"])
    seed0 = 200_007
    units = ev.plan("iv", "zero", "in_distribution", [TASK], cells, episodes_per_task=3,
                    num_envs=4 if shared else 2, seed0=seed0, shared=shared)
    log = ev.EpisodeLog(str(tmp_path))
    ev.run_units(P.ZeroPolicy(), units, log, backend="cpu", max_steps=2, say=lambda s: None)
    assert len(seen) == len(units) == (2 if shared else 4)  # 2 rounds of 2 episodes (of each cell: 2 x 2)
    by_episode: dict = {}
    for u, (names, keys) in zip(units, seen):
        for row, name in enumerate(names):
            by_episode.setdefault((u.seed, row % u.per_cell), {})[name] = keys[row].tolist()
    assert len(by_episode) == 4  # seeds 200007, 200008 x episodes 0, 1
    for (seed, e), per_cell in by_episode.items():
        assert set(per_cell) == {"ar", "adahorizon"}
        want = hand_key(seed, 0, 10, e)
        assert all(k == want for k in per_cell.values()), (seed, e, per_cell)
    # the records carry the same keys, and the report's check rejects a cell run on other episodes
    recs = log.records()
    assert all(r["key"] == hand_key(r["seed"], 0, 10, r["episode"]) for r in recs)
    assert er.check_paired(recs) == 4
    bad = [dict(r) for r in recs]
    bad[0]["key"] = hand_key(bad[0]["seed"] + 1, 0, 10, bad[0]["episode"])
    with pytest.raises(ValueError, match="not run on the same episodes"):
        er.check_paired(bad)


# ------------------------------------------------------------------------------ resume

def test_resume_after_a_torn_log_redoes_only_unfinished_batches(tmp_path):
    cells = ev.sweep.make_cells(["ar", "adahorizon"])
    units = ev.plan("iv", "zero", "in_distribution", [TASK, "close_drawer"], cells, episodes_per_task=4,
                    num_envs=4, seed0=5, shared=True)  # the pairing test's layout: compiled once
    assert len(units) == 4 and all(u.size == 4 for u in units)

    def run(log):
        return ev.run_units(P.ZeroPolicy(), units, log, backend="cpu", max_steps=2, say=lambda s: None)

    first = ev.EpisodeLog(str(tmp_path))
    assert run(first)["run"] == 4
    path = first.path
    full = open(path, "rb").read()
    lines = full.split(b"\n")[:-1]
    assert len(lines) == 16
    # kill -9 in the middle of the third unit's write: its first two lines whole, the third torn
    cut = len(b"\n".join(lines[:10])) + 1 + len(lines[10]) // 2
    with open(path, "wb") as f:
        f.write(full[:cut])
    log = ev.EpisodeLog(str(tmp_path))
    assert log.dropped == 3 and len(log.done) == 2  # the torn line and the partial unit's whole lines
    assert open(path, "rb").read() == b"\n".join(lines[:8]) + b"\n"  # rewritten without them
    r = run(log)
    assert (r["run"], r["skipped"]) == (2, 2)
    after = [json.loads(x) for x in open(path, "rb").read().split(b"\n")[:-1]]
    ids = [(x["unit"], x["cell"], x["episode"]) for x in after]
    assert len(ids) == 16 and len(set(ids)) == 16  # nothing duplicated, nothing missing
    strip = lambda x: {k: v for k, v in x.items() if k not in ("wall_s", "batch_wall_s", "warm")}  # noqa: E731
    assert sorted(map(json.dumps, map(strip, after))) == sorted(json.dumps(strip(json.loads(x))) for x in lines)
    # a unit appended twice (two runs on one folder) is read once; a rerun does nothing
    with open(path, "ab") as f:
        f.write(b"\n".join(lines[:4]) + b"\n")
    log = ev.EpisodeLog(str(tmp_path))
    assert log.dropped == 4 and len(log.records()) == 16
    assert run(log)["run"] == 0
    assert len(ev.read_records(str(tmp_path))) == 16


# ------------------------------------------------------------------------------ the report

def _rec(stage, ckpt, cell, suite, task, seed, episode, success, calls=4, steps=40, wall=0.5, params=None):
    return {"stage": stage, "checkpoint": ckpt, "cell": cell, "ensembler": cell.split("(")[0].split("@")[0],
            "suite": suite, "task": task, "seed": seed, "episode": episode, "success": bool(success),
            "key": [seed, episode, len(task)], "policy_calls": calls, "steps": steps, "wall_s": wall,
            "warm": True, "params": params}


def _write(tmp_path, recs):
    """The log as evidence.py writes it: one unit per (stage, checkpoint, cell, suite)."""
    by = {}
    for r in recs:
        by.setdefault((r["stage"], r["checkpoint"], r["cell"], r["suite"]), []).append(r)
    with open(os.path.join(tmp_path, "episodes.jsonl"), "w") as f:
        for k, rs in by.items():
            f.writelines(json.dumps(dict(r, unit="|".join(k), unit_size=len(rs))) + "\n" for r in rs)


def test_report_numbers_from_a_hand_made_log(tmp_path):
    ada = [1, 1, 1, 1, 1, 1, 1, 1, 0, 0]  # 8 / 10
    ar = [1, 1, 1, 0, 0, 0, 0, 1, 1, 0]  # 5 / 10: AdaHorizon-only wins 4 (eps 3-6), ar-only 1 (ep 8)
    recs = []
    for e in range(10):
        recs.append(_rec("iv", "step_200", "adahorizon", "in_distribution", "t", 9, e, ada[e], calls=6, steps=42,
                         wall=0.25))
        recs.append(_rec("iv", "step_200", "ar", "in_distribution", "t", 9, e, ar[e], calls=5, steps=40, wall=0.75))
        recs.append(_rec("iv", "step_100", "adahorizon", "in_distribution", "t", 9, e, e < 3))
        recs.append(_rec("iv", "step_100", "ar", "in_distribution", "t", 9, e, e < 5))
    for e in range(4):
        recs.append(_rec("iii", "step_200", "adahorizon", "ood_tasks", "u", 9, e, e < 2))
    grid = [(0.03, 0.06, 4, 7, 10), (0.01, 0.06, 4, 8, 20), (0.06, 0.06, 2, 6, 15), (0.0345, 0.07, 4, 7, 9)]
    for t, rp, m, k, calls in grid:
        cell = f"adahorizon(replan_threshold={rp:g})@{t:g}" if t == 0.0345 else \
            f"adahorizon(min_actions={m},replan_threshold={rp:g})@{t:g}"
        for e in range(10):
            recs.append(_rec("thresholds", "step_200", cell, "in_distribution", "t", 9, e, e < k, calls=calls,
                             params={"threshold": t, "replan_threshold": rp, "min_actions": m}))
    _write(tmp_path, recs)
    got = er.make_report(ev.read_records(str(tmp_path)), str(tmp_path))
    assert got["checkpoint"] == "step_200"  # the highest step is the final one
    iv = got["iv"]
    assert iv["adahorizon"]["rate"] == 0.8 and iv["ar"]["rate"] == 0.5
    assert iv["ar"]["paired"] == {"pairs": 10, "a_only": 4, "b_only": 1, "p": pytest.approx(12 / 32)}
    assert iv["adahorizon"]["calls_per_episode"] == 6 and iv["adahorizon"]["actions_per_call"] == 7.0
    assert iv["ar"]["wall_s_per_episode"] == 0.75 and iv["ar"]["actions_per_call"] == 8.0
    md = got["markdown"]
    assert "| AdaHorizon | 80.0 [49.0, 94.3] | 10 | (reference) | 6.0 | 7.00 | 0.25 | 96.8 |" in md
    assert ("| AR (whole discrete chunk) | 50.0 [23.7, 76.3] | 10 | 0.375 (4 / 1 of 10 pairs) | 5.0 | 8.00 | 0.75 "
            "| 96.4 |") in md
    # Table III: in-distribution from Table IV's AdaHorizon cell, OOD from stage iii
    assert got["iii"]["in_distribution"]["episodes"] == 10 and got["iii"]["ood_tasks"]["rate"] == 0.5
    assert "| ood_tasks | 50.0 [15.0, 85.0] | 4 | -30.0 | 90.0 | -10.0 |" in md
    # thresholds: (0.01: 8/10 at 20 calls) and the pick (7/10 at 9) are on the front; the pick beats
    # (0.03: 7/10 at 10 calls) and (0.06, min 2: 6/10 at 15 calls)
    pts = {(p["threshold"], p["min_actions"]): p for p in got["thresholds"]}
    assert [pts[k]["pareto"] for k in [(0.01, 4), (0.03, 4), (0.06, 2), (0.0345, 4)]] == [True, False, False, True]
    assert pts[(0.03, 4)]["default"] and pts[(0.0345, 4)]["calibrated"] and not pts[(0.01, 4)]["calibrated"]
    assert "| 0.03 | 0.06 | 4 | 70.0 [39.7, 89.2] | 10 | 10.0 | 4.00 |  | paper default |" in md
    # the checkpoints table: step_100 first; AdaHorizon's margin over the best baseline
    assert list(got["quality"]) == ["step_100", "step_200"]
    assert "| step_100 | " in md and "-20.0 vs ar" in md and "+30.0 vs ar, p=0.375" in md
    with open(os.path.join(tmp_path, "pareto.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_table_iii_with_a_second_ensembler_is_its_own_table_paired_with_adahorizon(tmp_path):
    """Stage iii with AdaHorizon and cont on the same episodes: AdaHorizon's Table III counts its
    own episodes only, cont's table takes its in-distribution row from Table IV's cont cell, and
    its McNemar column pairs it with AdaHorizon episode by episode."""
    ada = [1, 1, 0, 0, 0, 0]  # 2 / 6 on ood_tasks
    cont = [1, 1, 1, 1, 0, 1]  # 5 / 6: cont-only wins 3 (eps 2, 3, 5), AdaHorizon-only 0
    recs = []
    for e in range(6):
        recs.append(_rec("iii", "step_200", "adahorizon", "ood_tasks", "u", 9, e, ada[e]))
        recs.append(_rec("iii", "step_200", "cont", "ood_tasks", "u", 9, e, cont[e]))
    for e in range(10):
        recs.append(_rec("iv", "step_200", "adahorizon", "in_distribution", "t", 9, e, e < 8))
        recs.append(_rec("iv", "step_200", "cont", "in_distribution", "t", 9, e, e < 9))
    _write(tmp_path, recs)
    got = er.make_report(ev.read_records(str(tmp_path)), str(tmp_path))
    assert got["iii"]["ood_tasks"]["episodes"] == 6 and got["iii"]["ood_tasks"]["rate"] == pytest.approx(2 / 6)
    c = got["iii_by_ensembler"]["cont"]
    assert c["in_distribution"]["episodes"] == 10 and c["in_distribution"]["rate"] == 0.9
    assert c["ood_tasks"]["rate"] == pytest.approx(5 / 6)
    assert c["ood_tasks"]["paired_vs_adahorizon"] == {"pairs": 6, "a_only": 3, "b_only": 0, "p": pytest.approx(0.25)}
    md = got["markdown"]
    assert "## Table III with Cont-L1 (whole chunk)" in md
    assert "| ood_tasks | 83.3 [43.6, 97.0] | 6 | -6.7 | 90.0 | -10.0 | 0.250 (3 / 0 of 6 pairs) |" in md
    assert "| ood_tasks | 33.3 [9.7, 70.0] | 6 | -46.7 | 90.0 | -10.0 |" in md  # AdaHorizon's, its own six


def test_iii_ensemblers_are_checked_and_adahorizon_comes_first():
    from benchmarks import evidence as script

    assert script._iii_ensemblers("cont,adahorizon,cont") == ["adahorizon", "cont"]
    with pytest.raises(SystemExit, match="unknown foo"):
        script._iii_ensemblers("adahorizon,foo")


def test_grid_cells_and_the_calibrators_pick():
    cells = ev.grid_cells([0.01, 0.03], [0.06], [2, 4], calibrated=(0.041234, 0.09))
    assert len(cells) == 5
    assert [ev.cell_params(c) for c in cells][:2] == [{"threshold": 0.01, "replan_threshold": 0.06, "min_actions": 2},
                                                      {"threshold": 0.03, "replan_threshold": 0.06, "min_actions": 2}]
    assert ev.cell_params(cells[-1]) == {"threshold": 0.04123, "replan_threshold": 0.09, "min_actions": 4}
    # 75th / 90th percentile of the successful episodes' MADs, pooled (NumPy's linear interpolation)
    recs = [{"stage": "calibrate", "success": True, "mads": [[0.0, 0.1], [0.2, 0.3]]},
            {"stage": "calibrate", "success": False, "mads": [[5.0, 5.0]]},
            {"stage": "calibrate", "success": True, "mads": [[0.4]]}]
    assert ev.calibrated_pick(recs) == pytest.approx((0.3, 0.36))
    assert ev.calibrated_pick(recs[1:2]) is None


# ------------------------------------------------------------------------------ end to end

def test_script_end_to_end_on_a_random_checkpoint(tmp_path):
    """benchmarks/evidence.py on a random-weight debug checkpoint (load_policy), MuJoCo C: the
    evaluation seed stream of the run's config, then a resume that finds everything done."""
    from benchmarks import evidence as script
    from evla_jax.recipes import pipeline
    from tests.evaluation.evidence_checkpoint import write_random_checkpoint

    run = write_random_checkpoint(str(tmp_path / "run"), "debug", steps=(3,))
    out = str(tmp_path / "ev")
    argv = ["--checkpoint", f"{run}:3", "--tables", "iv", "--ensemblers", "ar,adahorizon", "--tasks", TASK,
            "--max_steps", "3", "--episodes_per_task", "1", "--num_envs", "2", "--batching", "shared",
            "--out", out, "--no-write"]
    got = script.main(argv)
    _, cfg, _ = script.run_info(run, 3)
    recs = ev.read_records(out)
    assert len(recs) == 2 and {r["cell"] for r in recs} == {"ar", "adahorizon"}
    assert all(r["seed"] == pipeline.eval_seed(cfg) == 200_007 and r["key"] == hand_key(200_007, 0, 10, 0)
               for r in recs)
    assert all(r["steps"] == 3 and r["policy_calls"] >= 1 and r["checkpoint"] == "step_3" for r in recs)
    assert got["iv"]["adahorizon"]["episodes"] == 1 and "Table IV" in open(os.path.join(out, "report.md")).read()
    meta = json.load(open(os.path.join(out, "meta.json")))
    assert meta["runs"][-1]["episodes_run"] == 2
    script.main(argv)  # resumed: nothing left to run
    assert json.load(open(os.path.join(out, "meta.json")))["runs"][-1]["episodes_run"] == 0
    assert len(ev.read_records(out)) == 2
    with pytest.raises(SystemExit, match="other settings"):
        script.main([x if x != "3" else "4" for x in argv])  # another --max_steps in the same folder


@pytest.mark.slow
def test_kill_9_mid_run_then_the_same_command_completes(tmp_path):
    """A real kill -9 of the script while it appends, then the same command: every batch once."""
    import signal
    import subprocess
    import sys
    import time

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = str(tmp_path / "ev")
    cmd = [sys.executable, os.path.join(root, "benchmarks", "evidence.py"), "--policy", "zero", "--tables", "iv",
           "--tasks", "open_drawer,close_drawer", "--max_steps", "2", "--episodes_per_task", "6", "--num_envs", "1",
           "--out", out, "--no-write"]
    env = dict(os.environ, PYTHONPATH=root, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path = os.path.join(out, "episodes.jsonl")
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and (not os.path.exists(path) or os.path.getsize(path) < 20_000):
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_killed = len(ev.read_records(out))
    assert 0 < n_killed < 72, n_killed  # 6 cells x 2 tasks x 6 episodes; killed part way
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recs = ev.read_records(out)
    ids = [(r["unit"], r["cell"], r["episode"]) for r in recs]
    assert len(ids) == 72 and len(set(ids)) == 72
    assert len(open(path).read().splitlines()) == 72  # the file holds each episode once
