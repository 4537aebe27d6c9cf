"""The episode logs committed under benchmarks/results/ (issue 40) re-make docs/evidence.md's tables
alone: `benchmarks/evidence.py --report --log ARCHIVE.jsonl.gz --out DIR`, no checkpoint, no
simulator. The expected rows are the numbers docs/evidence.md 3.4 and 3.5 print."""

from __future__ import annotations

import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

CASES = {
    # 3.4: runs/sim_cpu_h200 step 4,400, 504 paired episodes a cell
    "evidence_iv40_cpu.jsonl.gz": [
        "| Cont-L1 (whole chunk) | 68.5 [64.3, 72.4] | 504 | — | 2.9e-05 (52 / 17) | 3.6e-34 (237 / 42) | 7.4 | 7.62 |",
        "| AdaHorizon, normalized MAD (source=cont) | 63.7 [59.4, 67.8] | 504 | 0.001 (14 / 38) | 0.260 (45 / 34) |",
        "| ACT temporal ensembling | 61.5 [57.2, 65.7] | 504 | 2.9e-05 (17 / 52) | — |",
    ],
    # 3.5: runs/sim_cpu step 4,400, Table IV and Table III with the best two
    "evidence_iii40_cpu.jsonl.gz": [
        "| AdaHorizon, normalized MAD (source=cont) | 67.3 [63.0, 71.2] | 504 | 0.461 (20 / 26) | 0.892 (28 / 26) |",
        "| ood_tasks | 22.1 [17.3, 27.7] | 240 |",
        "| ood_tasks | 21.2 [16.5, 26.9] | 240 |",
    ],
}


@pytest.mark.parametrize("archive", sorted(CASES))
def test_the_committed_log_alone_re_makes_the_documented_rows(archive, tmp_path, capsys):
    from benchmarks import evidence as script

    path = os.path.join(ROOT, "benchmarks", "results", archive)
    out = script.main(["--report", "--log", path, "--out", str(tmp_path / "rep")])
    md = open(tmp_path / "rep" / "report.md").read()  # the file the report writes
    assert out["markdown"].strip() == md.strip()
    for row in CASES[archive]:
        assert row in md, f"{archive}: {row!r} not in the re-made report"
