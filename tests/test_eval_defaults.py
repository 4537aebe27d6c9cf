"""eval.py --checkpoint=RUN without --config: the run's own saved config gives the default seed (its
evaluation stream, disjoint from its training episodes), the tasks it trained on and its evaluation
settings (episodes per task, envs per batch, backend)."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r'''
import json, sys, types
run_config = json.loads(sys.argv[2])
sys.argv = ["eval.py", "--checkpoint=" + sys.argv[1], "--ensemblers=adahorizon"]
import eval as E
from absl import flags
from evla_jax.evaluation import policy as P, report, sweep

class Fake:
    pass

fake = Fake(); fake.run_config = run_config
P.load_policy = lambda *a, **k: fake
got = {}

def fake_sweep(policy, suites, cells, **kw):
    got.update(seeds=kw["seeds"], tasks=kw["tasks"], episodes=kw["episodes_per_task"], num_envs=kw["num_envs"],
               backend=kw["backend"])
    return types.SimpleNamespace(meta={}, records=[])

def fake_write(out, result, name):
    got["out"] = out
    raise SystemExit(0)

sweep.run_sweep = fake_sweep
report.write_report = fake_write
flags.FLAGS(sys.argv)
try:
    E.main([])
except SystemExit:
    pass
print("RESULT", json.dumps(got))
'''


@pytest.mark.parametrize("run_config, seeds, tasks, settings", [
    ({"seed": 11, "collect": {"tasks": "open_drawer,close_drawer"}, "eval": {}}, [200011],
     ["open_drawer", "close_drawer"], (10, 32, "auto")),  # eval.py's own defaults
    ({"seed": 11, "collect": {"tasks": ""}, "eval": {"seed": 5, "episodes_per_task": 8, "num_envs": 48,
                                                      "backend": "cpu"}}, [5], None, (8, 48, "cpu")),
])
def test_checkpoint_alone_evaluates_on_the_runs_evaluation_seed_and_tasks(tmp_path, run_config, seeds, tasks,
                                                                          settings):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path), json.dumps(run_config)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout.split("RESULT", 1)[1])
    # the reports go into the evaluated run's folder, not a shared runs/eval
    # and the run's own evaluation settings (episodes per task, envs, backend) where it saved them
    assert got == {"seeds": seeds, "tasks": tasks, "out": os.path.join(str(tmp_path), "eval"),
                   "episodes": settings[0], "num_envs": settings[1], "backend": settings[2]}
    assert seeds[0] != run_config["seed"]  # never the collection seed
