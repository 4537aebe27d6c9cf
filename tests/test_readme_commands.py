"""Every command the README shows, so that a README command cannot rot again (issue 45: its
LeRobot route failed on every call). The commands are parsed from README.md's fenced bash blocks
(continuation lines joined, `&&` split, comments dropped), plus the LeRobot route, which the README
gives inline (`--config.data.datasets="[('lerobot:...', 1.0)]"` with configs/so101.py).

  test_every_readme_command_is_mapped       each parsed command is in HOW below (a new or edited
                                            README command fails here until it is mapped)
  test_readme_commands_name_real_...        CI: every program exists, every flag is one its --help
                                            lists, every --config / --config.FIELD=VALUE loads and
                                            parses (cli.load_config / apply_override)
  test_the_readme_lerobot_override_...      CI: the LeRobot route through train.py's real flag
                                            parsing (absl + ml_collections), in-process and as a
                                            subprocess stopped by a --config.workdir that is a file
  test_readme_walkthrough_with_debug_sizes  slow: the commands run, mapped to debug sizes and
                                            small data (HOW says which and why)

HOW maps each README command to what the slow walk runs: "run" (the command itself, with debug
sizes appended), "debug" (its debug equivalent: the config's :debug variant, few steps, the run
the walk trained instead of runs/sim_cpu), or "check" (needs what CI has not: OpenVLA-7B weights,
the LIBERO dataset, the arm on a serial port, a phone camera; only checked by the CI tests).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")

HOW = {
    "pip install -e .": ("check", "installs the package: the environment running the tests has it"),
    "python train.py --config=configs/sim.py": ("debug", "the 30-minute CPU default: :debug, same pipeline (expert collection, training, evaluation)"),
    "bash scripts/test.sh": ("check", "the test suite itself"),
    "python -m evla_jax.export --checkpoint=runs/sim_cpu --out=exports/sim_cpu": ("debug", "the walk's debug run instead of runs/sim_cpu"),
    "python deploy/run_arm.py --policy=exports/sim_cpu --task=real/stack_block_on_block2 --seed=0": ("debug", "the walk's export, --max-steps=3"),
    "python train.py --config=configs/sim.py:gpu": ("check", "the 42M model for a GPU: config and overrides checked only"),
    "python train.py --config=configs/libero.py:spatial --config.data.data_dir=/data/modified_libero_rlds --config.init_from=ckpts/openvla-7b": ("check", "needs the LIBERO RLDS dataset and OpenVLA-7B weights"),
    "python train.py --config=configs/libero.py:spatial --config.data.fake=True": ("debug", "the 7B throughput run: configs/libero.py:debug with fake data, 1 step"),
    "python -m evla_jax.sim.collect --suite=real --episodes=100 --out=data/sim": ("debug", "1 episode of one task into a temporary folder"),
    "python -m evla_jax.weights.import_openvla --src=HF_DIR --out=CKPT": ("check", "needs an OpenVLA Hugging Face folder (14 GB)"),
    "python train.py --config=configs/libero.py:spatial --config.init_from=CKPT --config.data.data_dir=DATA": ("check", "needs imported weights and the LIBERO dataset"),
    "python eval.py --config=configs/sim.py --checkpoint=runs/sim_cpu --ensemblers=cont,ar,adahorizon,act_temporal,cogact,hybridvla": ("debug", "the walk's run, one task, 1 episode, 20 steps"),
    "python -m evla_jax.export --checkpoint=runs/X --out=exports/X": ("debug", "the walk's run"),
    "python deploy/run_arm.py --policy=exports/X": ("debug", "the walk's export, --max-steps=3"),
    "python deploy/calibration.py jog --port=/dev/ttyACM0 --out=cal.json": ("check", "needs the arm on a serial port"),
    "python deploy/run_arm.py --robot=serial --port=/dev/ttyACM0 --calibration=cal.json --camera=http://PHONE:4747/video --policy=exports/X --instruction \"pick up the ball ...\"": ("check", "needs the arm and a phone camera"),
    "python -m evla_jax.export --checkpoint=RUN --out=DIR --serving-layout=int8": ("debug", "the walk's run, int8 layout"),
    "python train.py --config=configs/so101.py --config.data.datasets=\"[('lerobot:/data/so101_pick', 1.0)]\"": ("debug", "the committed LeRobot v3.0 fixture, configs/so101.py:debug, 2 steps"),
}


def readme_commands() -> list[str]:
    text = open(README).read()
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in re.sub(r"\\\n\s*", " ", block).splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            out += [re.sub(r"\s+", " ", c.strip()) for c in line.split("&&") if c.strip()]
    m = re.search(r"`(--config\.data\.datasets=\"\[\('lerobot:[^`]*)`", text)
    assert m, "the README's LeRobot route (--config.data.datasets=\"[('lerobot:...', 1.0)]\") is gone"
    out.append(f"python train.py --config=configs/so101.py {m.group(1)}")
    return list(dict.fromkeys(out))


def test_every_readme_command_is_mapped():
    cmds = readme_commands()
    unmapped = [c for c in cmds if c not in HOW]
    assert not unmapped, f"README commands this test does not know: {unmapped}; add each to HOW"
    assert len(cmds) >= 15


def _program(argv: list[str]):
    """(the command to ask for --help, the flags given, the positional subcommand) of a python command."""
    assert argv[0] == "python", argv
    if argv[1] == "-m":
        prog, rest = ["-m", argv[2]], argv[3:]
    else:
        prog, rest = [argv[1]], argv[2:]
        assert os.path.isfile(os.path.join(ROOT, argv[1])), argv[1]
    sub = [rest[0]] if rest and not rest[0].startswith("-") else []
    flags = [a.split("=", 1)[0] for a in rest if a.startswith("--")]
    return prog + sub, flags


def _run(args, timeout=300, **env_extra):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", **env_extra)
    env.pop("EVLA_DEBUG", None)
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_readme_commands_name_real_entry_points_and_flags():
    from evla_jax import cli

    helps: dict = {}
    for cmd in readme_commands():
        argv = shlex.split(cmd)
        if argv[0] != "python":
            continue
        prog, flags = _program(argv)
        key = tuple(prog)
        if key not in helps:
            absl = prog[0] in ("train.py", "eval.py")
            p = _run([*prog, "--helpfull" if absl else "--help"], timeout=240)
            assert p.returncode == (1 if absl else 0), (prog, p.stderr[-2000:])  # absl's help exits 1
            helps[key] = p.stdout + p.stderr
        for f in flags:
            if f.startswith("--config."):
                continue
            assert re.search(rf"(^|\s|\[){re.escape(f)}\b", helps[key]), f"{cmd}: {f} is not a flag of {prog}"
        config = next((a.split("=", 1)[1] for a in argv if a.startswith("--config=")), None)
        if config:
            c = cli.load_config(config)
            for a, field, value in cli.config_overrides(argv):
                cli.apply_override(c, field, value, a)


def test_the_readme_lerobot_override_parses_through_absl(tmp_path, monkeypatch):
    from absl import flags
    from ml_collections import config_flags

    from evla_jax import cli

    cmd = readme_commands()[-1]
    argv = shlex.split(cmd)[1:]
    override = next(a for a in argv if a.startswith("--config.data.datasets="))
    cli.register_list_parser()
    def parse(args):  # ml_collections reads the overrides from sys.argv
        monkeypatch.setattr(sys, "argv", args)
        fv = flags.FlagValues()
        config_flags.DEFINE_config_file("config", None, "", flag_values=fv)
        fv(args)
        return fv

    fv = parse(["train.py", "--config=configs/so101.py", override])
    assert list(map(tuple, fv.config.data.datasets)) == [("lerobot:/data/so101_pick", 1.0)]
    fv2 = parse(["train.py", "--config=configs/so101.py", "--config.data.datasets=(('lerobot:/x', 2.0),)"])  # tuple form
    assert list(map(tuple, fv2.config.data.datasets)) == [("lerobot:/x", 2.0)]
    # the real command: it gets past flag parsing (where it failed on every call) to the first
    # check of main(), stopped there by a workdir that is a file, before any data is read
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    p = _run([*argv, f"--config.workdir={blocker}"], timeout=240)
    assert p.returncode == 1, p.stderr[-2000:]
    assert "not supported for overriding" not in p.stderr and "Traceback" not in p.stderr
    assert f"--config.workdir={blocker} is a file" in p.stderr


@pytest.mark.slow  # collection, training, evaluation and exports: minutes on 2 cores
def test_readme_walkthrough_with_debug_sizes(tmp_path):
    def ok(args, **kw):
        p = _run(args, timeout=1800, **kw)
        assert p.returncode == 0, (args, p.stdout[-2000:], p.stderr[-3000:])
        return p

    run = str(tmp_path / "sim_debug")
    data = str(tmp_path / "data")
    # python train.py --config=configs/sim.py (as :debug: collect, train, evaluate)
    ok(["train.py", "--config=configs/sim.py:debug", f"--config.workdir={run}", f"--config.data.data_dir={data}",
        "--config.train.steps=2", "--config.optim.total_steps=2", "--config.collect.tasks=open_drawer",
        "--config.collect.episodes=2"])
    # python -m evla_jax.export --checkpoint=runs/sim_cpu --out=exports/sim_cpu (and runs/X, int8)
    ok(["-m", "evla_jax.export", f"--checkpoint={run}", f"--out={tmp_path}/exports/sim", "--platforms=cpu"])
    ok(["-m", "evla_jax.export", f"--checkpoint={run}", f"--out={tmp_path}/exports/int8", "--platforms=cpu",
        "--serving-layout=int8"])
    # python deploy/run_arm.py --policy=exports/sim_cpu --task=real/stack_block_on_block2 --seed=0
    ok(["deploy/run_arm.py", f"--policy={tmp_path}/exports/sim", "--task=real/stack_block_on_block2", "--seed=0",
        "--max-steps=3"])
    ok(["deploy/run_arm.py", f"--policy={tmp_path}/exports/int8", "--max-steps=3"])
    # python eval.py --config=configs/sim.py --checkpoint=runs/sim_cpu --ensemblers=<all six>
    ok(["eval.py", "--config=configs/sim.py:debug", f"--checkpoint={run}",
        "--ensemblers=cont,ar,adahorizon,act_temporal,cogact,hybridvla", "--episodes_per_task=1", "--num_envs=2",
        "--tasks=open_drawer", "--max_steps=20", "--videos=0"])
    # python -m evla_jax.sim.collect --suite=real --episodes=100 --out=data/sim
    ok(["-m", "evla_jax.sim.collect", "--suite=real", "--episodes=1", "--tasks=open_drawer", f"--out={tmp_path}/col"])
    # python train.py --config=configs/libero.py:spatial --config.data.fake=True (as :debug, 1 step)
    ok(["train.py", "--config=configs/libero.py:debug", "--config.data.fake=True", f"--config.workdir={tmp_path}/lib",
        "--config.train.steps=1"])
    # the LeRobot route, with the README's own list override (the path mapped to the fixture)
    override = next(a for a in shlex.split(readme_commands()[-1]) if a.startswith("--config.data.datasets="))
    fixture = os.path.join(ROOT, "tests", "data", "fixtures", "lerobot", "v30")
    p = ok(["train.py", "--config=configs/so101.py:debug", override.replace("/data/so101_pick", fixture),
            f"--config.workdir={tmp_path}/so101", "--config.eval.enabled=False"])
    assert "final loss" in p.stdout
