"""Ensemblers that judge the heads in normalized units get the policy's dataset statistics from
the sweep (evaluation/sweep.py), and eval.py's --blind runs the blind control beside the cells."""

import json
import os
import subprocess
import sys
import types

import numpy as np
import pytest

from evla_jax.evaluation import evaluate
from evla_jax.evaluation.policy import ExpertPolicy

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class _ExpertWithStats(ExpertPolicy):
    """The expert's replay with a dataset's action statistics, as a trained VLA carries them."""

    statistics = types.SimpleNamespace(action=types.SimpleNamespace(q01=-0.02 * np.ones(7), q99=0.02 * np.ones(7)))


def test_a_normalized_ensembler_gets_the_policys_statistics():
    r = evaluate(_ExpertWithStats(), "real", ["cont", "adahorizon_norm"], episodes_per_task=2, num_envs=4, seed=3,
                 videos=0, progress=False, tasks=["open_drawer"], backend="cpu")
    by = {}
    for x in r["records"]:
        by.setdefault(x["cell"], {})[x["episode"]] = x["success"]
    # the replay's two heads are identical: the normalized rule executes every chunk whole, as cont
    assert by["cont"] == by["adahorizon_norm"] and all(by["cont"].values())
    with pytest.raises(ValueError, match="q01 / q99"):  # a policy without statistics: the fix is named
        evaluate(ExpertPolicy(), "real", "adahorizon_norm", episodes_per_task=1, num_envs=1, seed=3, videos=0,
                 progress=False, tasks=["open_drawer"], backend="cpu")


def test_eval_py_blind_adds_the_blind_cells(tmp_path):
    cmd = [sys.executable, "eval.py", "--policy=expert", "--ensemblers=cont", "--tasks=open_drawer",
           "--episodes_per_task=2", "--num_envs=2", "--seeds=5", "--max_steps=20", "--videos=0", "--blind",
           f"--out={tmp_path}", "--name=b"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stderr[-2000:]
    with open(tmp_path / "b" / "episodes.json") as f:
        records = json.load(f)["episodes"]
    cells = sorted({r["cell"] for r in records})
    assert cells == ["cont", "cont (blind)"], cells
    assert sum(bool(r.get("blind")) for r in records) == 2 and len(records) == 4
    assert "cont (blind)" in (tmp_path / "b" / "results.md").read_text()
