"""Table IV with the variants (issue 40): cells by name with options (benchmarks/adahorizon_variants.py),
the report's all-cells table paired with Cont-L1, ACT and AdaHorizon (McNemar by hand) and its
per-task successes, and the compressed episode log (.jsonl.gz) from which --report re-makes every
table alone. A slow test runs the script with a calibrated variant on a random checkpoint."""

from __future__ import annotations

import gzip
import json
import os

import numpy as np
import pytest

from benchmarks import adahorizon_variants as AV
from evla_jax.evaluation import evidence as ev
from evla_jax.evaluation import evidence_report as er

Q01 = [-0.01, -0.02, -0.02, -0.02, -0.08, -0.2, 0.0]
Q99 = [0.02, 0.02, 0.03, 0.02, 0.03, 0.2, 1.0]


def _rec(cell, task, e, ok, ensembler=None, options=None, calls=6, steps=40):
    return {"stage": "iv", "checkpoint": "step_9", "suite": "in_distribution", "task": task, "seed": 9, "episode": e,
            "cell": cell, "ensembler": ensembler or cell, "ensembler_options": options or {},
            "label": None if options is None else "X " + cell, "success": bool(ok), "steps": steps,
            "policy_calls": calls, "queries": calls, "length": steps, "wall_s": 0.1, "key": [9, e, hash(task) % 97],
            "params": None, "threshold": None}


def _log(tmp_path, recs):
    by = {}
    for r in recs:  # one unit per (cell, task), as evidence.plan makes them
        by.setdefault((r["cell"], r["task"]), []).append(r)
    path = os.path.join(tmp_path, "episodes.jsonl")
    with open(path, "w") as f:
        for key, rs in by.items():
            f.writelines(json.dumps(dict(r, unit="|".join(key), unit_size=len(rs))) + "\n" for r in rs)
    return path


def test_variants_table_pairs_each_cell_with_cont_act_and_adahorizon(tmp_path):
    # 10 episodes (5 per task); the variant wins 3 episodes Cont-L1 loses and loses 1 it wins
    cont = [1, 1, 0, 0, 0, 1, 1, 0, 1, 0]
    act = [1, 1, 1, 0, 0, 1, 1, 1, 1, 0]
    ada = [0, 1, 0, 0, 0, 1, 0, 0, 1, 0]
    var = [1, 0, 1, 1, 1, 1, 1, 0, 1, 0]
    recs = []
    for e in range(10):
        task = "open_drawer" if e < 5 else "pick"
        ep = e % 5
        recs += [_rec("cont", task, ep, cont[e]), _rec("act_temporal", task, ep, act[e], calls=40),
                 _rec("adahorizon", task, ep, ada[e]),
                 _rec("adahorizon_norm(source=cont)", task, ep, var[e], "adahorizon_norm", {"source": "cont"}, calls=8)]
    _log(tmp_path, recs)
    got = er.make_report(ev.read_records(str(tmp_path)), str(tmp_path))
    v = got["iv_all"]["adahorizon_norm(source=cont)"]
    assert v["rate"] == 0.7 and v["calls_per_episode"] == 8
    # vs cont: variant-only wins eps 2, 3, 4 (3); cont-only ep 1 (1): p = 2 * P[Bin(4, .5) <= 1] = 0.625
    assert v["vs_cont"] == {"pairs": 10, "a_only": 3, "b_only": 1, "p": pytest.approx(0.625)}
    # vs ACT: variant-only eps 3, 4; ACT-only eps 1, 7
    assert v["vs_act"] == {"pairs": 10, "a_only": 2, "b_only": 2, "p": pytest.approx(1.0)}
    assert (v["vs_adahorizon"]["a_only"], v["vs_adahorizon"]["b_only"]) == (5, 1)  # eps 0, 2, 3, 4, 6 / ep 1
    assert v["per_task"] == {"open_drawer": [4, 5], "pick": [3, 5]}
    md = got["markdown"]
    assert "## Table IV with the variants (issue 40)" in md
    assert "| X adahorizon_norm(source=cont) | 70.0 [39.7, 89.2] | 10 | 0.625 (3 / 1) | 1.000 (2 / 2) |" in md
    # the paper's order (cont, adahorizon, ACT), then the variants
    assert "| open_drawer | 2 / 5 | 1 / 5 | 3 / 5 | 4 / 5 |" in md
    assert got["iv"]["cont"]["rate"] == 0.5  # the paper's table is unchanged beside it


def test_the_compressed_log_alone_re_makes_the_tables(tmp_path):
    recs = [_rec(c, "t", e, (e + i) % 3 == 0) for i, c in enumerate(["cont", "adahorizon", "act_temporal"])
            for e in range(6)]
    _log(tmp_path, recs)
    full = ev.read_records(str(tmp_path))
    path = ev.write_compressed(full, str(tmp_path / "arch" / "log.jsonl.gz"))
    with gzip.open(path, "rt") as f:
        lines = [json.loads(x) for x in f]
    assert lines == full and all(k in lines[0] for k in ("stage", "suite", "task", "seed", "episode", "ensembler",
                                                         "ensembler_options", "success", "steps", "policy_calls"))
    assert open(path, "rb").read() == open(ev.write_compressed(full, str(tmp_path / "b.jsonl.gz")), "rb").read()
    a = er.make_report(full, str(tmp_path))["markdown"]
    os.remove(tmp_path / "episodes.jsonl")
    os.rename(path, tmp_path / "episodes.jsonl.gz")
    b = er.make_report(ev.read_records(str(tmp_path)), str(tmp_path))["markdown"]
    c = er.make_report(ev.read_records(str(tmp_path / "episodes.jsonl.gz")), str(tmp_path))["markdown"]
    assert a == b == c
    with pytest.raises(FileNotFoundError, match="jsonl.gz"):
        ev.read_records(str(tmp_path / "nothing"))


def test_cell_specs_by_name_with_options():
    specs = AV.parse("cont,adahorizon,adahorizon_norm:source=cont,adahorizon_norm:threshold=calibrated,act_decay")
    assert [s["name"] for s in specs] == ["cont", "adahorizon", "adahorizon_norm", "adahorizon_norm", "act_decay"]
    assert AV.needs_stats(specs) and not AV.needs_stats(specs[:2])
    r = [AV.resolve(s, (np.array(Q01), np.array(Q99))) for s in specs]
    assert r[0] == {"name": "cont"} and r[2]["q01"] == tuple(Q01) and r[2]["source"] == "cont"
    assert AV.is_calibrated(r[3]) and AV.calibration_spec(r[3]) == {k: v for k, v in r[3].items() if k != "threshold"}
    assert "q01" not in r[4]
    cells = ev.sweep.make_cells([r[2]])
    assert ev.cell_label(cells[0]) == "AdaHorizon, normalized MAD (source=cont)"
    assert ev.cell_options(cells[0])["q99"] == Q99
    cmd = AV.export_command("runs/x", dict(r[2], threshold=0.4, replan_threshold=0.9))
    assert "--ensembler=adahorizon_norm" in cmd and '"threshold": 0.4' in cmd and "q01" not in cmd
    with pytest.raises(SystemExit, match="statistics"):
        AV.resolve(specs[2], None)
    with pytest.raises(SystemExit, match="twice"):
        AV.parse("cont,cont")
    with pytest.raises(ValueError, match="unknown ensembler"):
        AV.parse("cont,adahorizon_nrom")


@pytest.mark.slow
def test_script_runs_a_calibrated_variant_then_reports_from_the_archive(tmp_path):
    """benchmarks/evidence.py on a random checkpoint: adahorizon_norm calibrated on validation
    seeds (its config file written), Table IV with it and cont; --report --log from the .jsonl.gz."""
    from benchmarks import evidence as script
    from evla_jax.actions import calibrate
    from tests.evaluation.evidence_checkpoint import write_random_checkpoint

    run = write_random_checkpoint(str(tmp_path / "run"), "debug", steps=(3,))
    out, arch = str(tmp_path / "ev"), str(tmp_path / "results" / "iv.jsonl.gz")
    argv = ["--checkpoint", f"{run}:3", "--tables", "iv", "--ensemblers",
            "cont,adahorizon,adahorizon_norm:threshold=calibrated:min_actions=2", "--tasks", "pick_block_away",
            "--max_steps", "4", "--episodes_per_task", "1", "--calib_episodes_per_task", "1", "--num_envs", "3",
            "--batching", "shared", "--out", out, "--no-write", "--archive", arch]
    script.main(argv)
    recs = ev.read_records(arch)
    assert {r["stage"] for r in recs} == {"iv", "calibrate"}
    cal = [r for r in recs if r["stage"] == "calibrate"]
    assert all(r["seed"] == 100_007 and r["ensembler"] == "adahorizon_norm" for r in cal)
    files = [f for f in os.listdir(out) if f.startswith("ensembler_adahorizon_norm")]
    assert len(files) == 1
    cfg = calibrate.load_ensembler_config(os.path.join(out, files[0]))
    assert cfg["min_actions"] == 2 and len(cfg["q01"]) == 7
    script.main(["--report", "--log", arch, "--out", str(tmp_path / "rep")])
    assert "Table IV" in open(tmp_path / "rep" / "report.md").read()


def test_a_variants_threshold_grid_is_cells_with_their_thresholds_as_options():
    spec = {"name": "adahorizon_norm", "source": "cont", "q01": tuple(Q01), "q99": tuple(Q99)}
    cells = ev.grid_cells([0.1, 0.3], [0.5], [2, 4], calibrated=(0.2345678, 0.61), spec=spec)
    assert len(cells) == 5 and all(c.threshold is None for c in cells)
    params = [ev.cell_params(c) for c in cells]
    assert params[0] == {"threshold": 0.1, "replan_threshold": 0.5, "min_actions": 2}
    assert params[-1] == {"threshold": 0.2346, "replan_threshold": 0.61, "min_actions": 4}
    assert ["min_actions=" not in c.label for c in cells] == [False] * 4 + [True]  # the report's Calibrator marker
    assert ev.cell_params(ev.sweep.make_cells([spec])[0]) is None  # no thresholds given: not a grid point
    paper = ev.grid_cells([0.03], [0.06], [4])
    assert [c.label for c in paper] == ["adahorizon(min_actions=4,replan_threshold=0.06)@0.03"]
