"""Training on a mesh of two CPU devices (train.host_devices=2, as the CPU default trains) through
train_from_config's own wiring: the data-parallel step, the held-out validation and the closed-loop
check in the twin, whose evaluator runs on one device (the weights are gathered onto it)."""

import json
import os
import pathlib
import subprocess
import sys

SCRIPT = r'''
import json, sys
from evla_jax import cli
assert cli.host_devices(2)
import jax
from tests.training.test_memory_source import config_and_episodes
from evla_jax.recipes.pipeline import train_from_config

c, ds, _ = config_and_episodes(sys.argv[1])
c.collect.tasks = "open_drawer"
c.train.eval_every, c.train.eval_episodes, c.eval.num_envs = 2, 1, 1
out = train_from_config(c, log=print, memory={ds.name: ds}, progress=False)
rows = [dict(h) for h in out["train"]["history"]]
print("RESULT", json.dumps({"devices": len(jax.devices()), "rows": rows}, default=float))
'''


def test_two_host_devices_train_validate_and_run_the_closed_loop_check(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(pathlib.Path(__file__).resolve().parents[2]))
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "run")], capture_output=True, text=True,
                         timeout=900, cwd=env["PYTHONPATH"], env=env)
    assert run.returncode == 0, run.stderr[-3000:]
    res = json.loads(run.stdout.split("RESULT", 1)[1])
    assert res["devices"] == 2
    kinds = {r.get("kind", "train") for r in res["rows"]}
    assert "closed_loop" in kinds, res["rows"]
    closed = [r for r in res["rows"] if r.get("kind") == "closed_loop"]
    assert closed[0]["step"] == 2 and closed[0]["episodes"] == 1 and 0.0 <= closed[0]["success"] <= 1.0
    train = [r for r in res["rows"] if r.get("kind", "train") == "train"]
    assert [r["step"] for r in train] == [1, 2] and all(r["loss"] > 0 for r in train)
