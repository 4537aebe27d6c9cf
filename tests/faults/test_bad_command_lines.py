"""Bad command lines, as a careless user types them (issue 45), each run as the real command in a
subprocess: the exit status, ONE line on stderr naming the input and what to do (no traceback, no
absl FATAL block), and nothing written. All of these fail before any model, data or compile:
each run costs only the interpreter's start and the imports before the check."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def run(args, cwd=ROOT, timeout=240):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.pop("EVLA_DEBUG", None)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def one_line(p, prog: str) -> str:
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert "Traceback" not in p.stderr and "FATAL" not in p.stderr, p.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), p.stderr[-3000:]
    return lines[0]


def files_under(folder) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


# (arguments after train.py, exit status, what the line must contain)
TRAIN_CASES = [
    (["--config=configs/sim.py:bogus"], 2, ["--config=configs/sim.py:bogus", "unknown variant 'bogus'", "use cpu", "debug"]),
    (["--config=configs/sim.py:debug", "--config.train.nosuch=3"], 2,
     ["--config.train.nosuch=3", "no field 'nosuch' in train", "steps"]),
    (["--config=configs/sim.py:debug", "--config.nosuchsection.x=3"], 2,
     ["--config.nosuchsection.x=3", "no section 'nosuchsection'", "train"]),
    (["--config=configs/sim.py:debug", "--config.train.steps=abc"], 2,
     ["--config.train.steps=abc", "takes an int", "--config.train.steps="]),
    (["--config=configs/sim.py:debug", "--config.data.datasets=[('evla_sim_real', 1.0"], 2,
     ["--config.data.datasets=", "Python literal", "[('evla_sim_real"]),
    (["--config=configs/sim.py:debug", "--config.data.datasets=evla_sim_real"], 2,
     ["--config.data.datasets=evla_sim_real", "Python literal"]),
    (["--config=configs/sim.py:debug", "--config.train=3"], 2, ["--config.train=3", "is a section", "--config.train.FIELD"]),
    (["--config=configs/sim.py:debug", "--config.data.augment=maybe"], 2, ["--config.data.augment=maybe", "bool"]),
]


@pytest.mark.parametrize("args,code,says", TRAIN_CASES, ids=[c[0][-1] for c in TRAIN_CASES])
def test_train_py_config_and_overrides(tmp_path, args, code, says):
    p = run(["train.py", *args, f"--config.workdir={tmp_path}/run", f"--config.data.data_dir={tmp_path}/data"]
            if args[0] != "--config=configs/sim.py:bogus" else ["train.py", *args])
    assert p.returncode == code, p.stderr[-2000:]
    line = one_line(p, "train.py")
    for s in says:
        assert s in line, line
    assert files_under(tmp_path) == [] and os.listdir(tmp_path) == []


@pytest.mark.parametrize("under", [False, True])
def test_train_py_workdir_that_is_a_file_is_refused_before_collecting(tmp_path, under):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    wd = f / "run" if under else f
    p = run(["train.py", "--config=configs/sim.py:debug", f"--config.workdir={wd}",
             f"--config.data.data_dir={tmp_path}/data"])
    assert p.returncode == 1
    line = one_line(p, "train.py")
    assert f"--config.workdir={wd}" in line and "not a folder" in line and "--config.workdir=runs/" in line
    assert sorted(os.listdir(tmp_path)) == ["notes.txt"] and f.read_text() == "mine"  # no data collected


@pytest.mark.parametrize("args,says", [
    (["--episodes_per_task=0"], ["--episodes_per_task=0", "not a positive integer"]),
    (["--seeds=abc"], ["--seeds=abc", "comma-separated integers", "--seeds=200007"]),
    (["--seeds=1,x"], ["--seeds=1,x", "comma-separated integers"]),
    (["--num_envs=0"], ["--num_envs=0", "not a positive integer"]),
    (["--thresholds=0.1,high"], ["--thresholds=0.1,high", "comma-separated numbers"]),
])
def test_eval_py_flags(tmp_path, args, says):
    p = run(["eval.py", "--policy=expert", f"--out={tmp_path}/eval", *args])
    assert p.returncode == 2, p.stderr[-2000:]
    line = one_line(p, "eval.py")
    for s in says:
        assert s in line, line
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("args,says", [
    (["--hz=0"], ["--hz=0.0", "rate > 0"]),
    (["--max-steps=0"], ["--max-steps=0", ">= 1"]),
    (["--policy-delay-ms=-5"], ["--policy-delay-ms=-5.0", ">= 0"]),
])
def test_run_arm_flags(tmp_path, args, says):
    p = run(["deploy/run_arm.py", f"--report={tmp_path}/r.json", *args])
    assert p.returncode == 1, p.stderr[-2000:]
    line = one_line(p, "run_arm.py")
    for s in says:
        assert s in line, line
    assert os.listdir(tmp_path) == []
