"""evla_jax/cli.py in-process and in small subprocesses (no model): which errors become one line,
the warp-print filter, absl's INFO logs after flag parsing, the --config pre-check."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

from evla_jax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _py(code: str, *args, env=None, timeout=120):
    e = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    e.pop("EVLA_DEBUG", None)
    e.update(env or {})
    return subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, env=e, capture_output=True,
                          text=True, timeout=timeout)


def _raise_here(exc):
    raise exc


def test_project_errors_are_told_apart_from_bugs_and_library_errors():
    from evla_jax.checkpoints import CheckpointError

    def caught(fn):
        try:
            fn()
        except Exception as e:
            return e

    # raised by a line of this project (this test file is not project code: call project code)
    from evla_jax.sim import tasks

    ours = caught(lambda: tasks.get_task("real/no_such_task"))
    assert isinstance(ours, (KeyError, ValueError)) and cli.is_project_error(ours)
    assert cli.is_project_error(caught(lambda: cli_raise(CheckpointError("no checkpoint in X"))))
    # a bug (TypeError) raised in our code, and an error raised inside a library, keep tracebacks
    assert not cli.is_project_error(caught(lambda: cli_raise(TypeError("bad call"))))
    assert not cli.is_project_error(caught(lambda: cli_raise(NotImplementedError("todo"))))
    assert not cli.is_project_error(caught(lambda: __import__("json").loads("{")))  # inside a library
    assert not cli.is_project_error(caught(lambda: _raise_here(ValueError("from tests/"))))


def cli_raise(exc):
    """An exception raised from a frame inside evla_jax/ (cli.py's own one_line raises nothing,
    so route through exec with a project filename)."""
    code = compile("raise exc", os.path.join(ROOT, "evla_jax", "cli.py"), "exec")
    exec(code, {"exc": exc})


def test_one_line_joins_lines_and_unquotes_key_errors():
    assert cli.one_line(KeyError("no statistics for 'x'")) == "no statistics for 'x'"
    assert cli.one_line(ValueError("first\n  second\n")) == "first second"
    assert cli.one_line(RuntimeError()) == "RuntimeError"


def test_the_warp_filter_drops_only_the_absent_package_lines():
    assert cli._WARP_ABSENT.match("Failed to import warp: No module named 'warp'\n")
    assert cli._WARP_ABSENT.match("Failed to import mujoco_warp: No module named 'warp'\n")
    assert not cli._WARP_ABSENT.match("Failed to import warp: CUDA driver version is insufficient\n")
    assert not cli._WARP_ABSENT.match("something else\n")


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="warp is installed: nothing printed")
def test_importing_mjx_after_quiet_prints_nothing():
    loud = _py("import mujoco.mjx")
    assert loud.returncode == 0, loud.stderr[-2000:]
    assert "Failed to import warp" in loud.stdout  # the noise this removes (mujoco-mjx prints it)
    quiet = _py("from evla_jax import cli; cli.quiet(); import mujoco.mjx; print('imported')")
    assert quiet.returncode == 0, quiet.stderr[-2000:]
    assert quiet.stdout.strip() == "imported"


ABSL_APP = """
import sys
from evla_jax import cli
cli.quiet()
from absl import flags, logging
flags.DEFINE_bool("debug", False, "")
def main(argv):
    logging.info("an info line")
    logging.warning("a real warning")
    from evla_jax.sim import tasks
    tasks.get_task("real/no_such_task")  # a project error: one line
cli.run_absl(main, "app.py")
"""


def test_absl_app_keeps_warnings_drops_info_and_errors_in_one_line():
    p = _py(ABSL_APP)
    assert p.returncode == 1
    assert "a real warning" in p.stderr and "an info line" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("app.py:")]
    assert len(lines) == 1 and lines[0].startswith("app.py: error: task 'real/no_such_task'"), p.stderr
    assert lines[0].endswith("[--debug shows the traceback]") and "Traceback" not in p.stderr


def test_debug_flag_and_environment_variable_show_the_traceback():
    code = ("from evla_jax import cli\n"
            "from evla_jax.sim import tasks\n"
            "cli.run(lambda: tasks.get_task('real/no_such_task'), 'x.py')\n")
    plain = _py(code)
    assert plain.returncode == 1 and "Traceback" not in plain.stderr
    assert plain.stderr.strip().startswith("x.py: error: ") and len(plain.stderr.strip().splitlines()) == 1
    for extra, env in ((["--debug"], None), ([], {"EVLA_DEBUG": "1"})):
        p = _py(code, *extra, env=env)
        assert p.returncode == 1 and "Traceback" in p.stderr, (extra, env, p.stderr[-1000:])


def test_config_flag_pointing_nowhere_is_one_line(tmp_path):
    with pytest.raises(SystemExit) as e:
        cli.check_config_flag(["train.py", f"--config={tmp_path}/nope.py:debug"])
    assert e.value.code == 2
    cli.check_config_flag(["train.py", "--config", os.path.join(ROOT, "configs", "sim.py") + ":debug"])
    cli.check_config_flag(["eval.py"])  # no --config and no default: nothing to check
