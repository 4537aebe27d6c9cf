"""`deploy/run_arm.py --ensembler NAME` (issue 40): every registered ensembler, the variants
included, is accepted by name; the name is checked against the export's manifest, whose
ensembler_config carries the calibrated thresholds (compiled into the artifact, so run_arm takes
no thresholds of its own); a mismatch names the export line that fixes it. No policy is loaded."""

from __future__ import annotations

import json

import pytest

from deploy import run_arm
from evla_jax.actions.names import NAMES

CALIBRATED = {"threshold": 0.0568, "replan_threshold": 0.0985, "source": "cont", "gripper_threshold": 0.5,
              "min_actions": 4, "q01": [-0.02] * 6 + [0.0], "q99": [0.02] * 6 + [1.0]}


def _export(tmp_path, name="adahorizon_norm", config=CALIBRATED):
    d = tmp_path / "export"
    d.mkdir()
    (d / "manifest.json").write_text(json.dumps({"policy": {"ensembler": name, "ensembler_config": config}}))
    return str(d)


@pytest.mark.parametrize("name", ["adahorizon_norm", "act_decay", "cogact_norm"])
def test_the_variants_are_choices_by_name(name, tmp_path):
    assert {"adahorizon_norm", "act_decay", "cogact_norm"} <= set(NAMES)
    a = run_arm.parse_args(["--ensembler", name, "--policy", "expert"])
    assert a.ensembler == name
    run_arm.check_arguments(a)  # no export to check against: accepted


def test_an_unknown_name_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit):
        run_arm.parse_args(["--ensembler", "adahorizon_nrom"])
    assert "invalid choice: 'adahorizon_nrom'" in capsys.readouterr().err


def test_a_calibrated_export_of_the_same_variant_is_accepted(tmp_path):
    d = _export(tmp_path)
    run_arm.check_arguments(run_arm.parse_args(["--policy", d, "--ensembler", "adahorizon_norm"]))
    run_arm.check_arguments(run_arm.parse_args(["--policy", d]))  # no --ensembler: the export's own


def test_an_export_of_another_ensembler_is_refused_with_the_export_line(tmp_path):
    d = _export(tmp_path, name="adahorizon", config={"threshold": 0.03})
    with pytest.raises(ValueError) as e:
        run_arm.check_arguments(run_arm.parse_args(["--policy", d, "--ensembler", "adahorizon_norm"]))
    msg = str(e.value)
    assert "carries 'adahorizon'" in msg and "--ensembler=adahorizon_norm" in msg and "--ensembler-config" in msg


def test_a_broken_manifest_is_refused(tmp_path):
    d = tmp_path / "export"
    d.mkdir()
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a valid export manifest"):
        run_arm.check_arguments(run_arm.parse_args(["--policy", str(d), "--ensembler", "adahorizon_norm"]))
