"""What every command-line entry point shares. Imported FIRST by train.py, eval.py,
deploy/run_arm.py, `python -m evla_jax.sim.collect` and `python -m evla_jax.export`:

  quiet()               start-up noise off, real warnings kept: TensorFlow's C++ INFO logs,
                        mujoco-mjx's `Failed to import warp` prints (only the lines that say the
                        optional `warp` package is absent), absl/Orbax/jax INFO logs (WARNING and
                        above still show)
  run(fn, prog)         runs an entry point: this project's own errors become ONE line on stderr
                        naming the problem and the fix (exit 1), Ctrl-C one line (exit 130);
                        `--debug` or EVLA_DEBUG=1 shows the traceback instead. Errors raised
                        outside this project's code (bugs, library failures) keep their traceback.
  run_absl(main, prog)  the same around absl's app.run (INFO logs off once the flags are parsed)
  check_config_flag()   a missing --config file, said before the slow imports
  host_devices(n)       split the host CPU into n XLA devices (before JAX starts its backends),
                        so a data-parallel mesh keeps every core busy on a CPU-only machine

Nothing here imports jax or knows about training, evaluation or robots.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import io
import os
import re
import sys
import traceback
from typing import Callable, NoReturn

INTERRUPTED = 130  # the shell's status for a process ended by SIGINT (128 + 2)
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_OURS = tuple(os.path.join(_ROOT, d) + os.sep for d in ("evla_jax", "deploy", "configs")) + tuple(
    os.path.join(_ROOT, f) for f in ("train.py", "eval.py"))
# The errors this project raises on purpose, with a message saying what to do. Others are bugs.
_USER_ERRORS = (ValueError, LookupError, OSError, RuntimeError)
_NOT_USER_ERRORS = (NotImplementedError, RecursionError)


# ----------------------------------------------------------------------------- quiet start-up

_WARP_ABSENT = re.compile(r"^Failed to import (warp|mujoco_warp): No module named '?(warp|mujoco_warp)\b")


class _WarpPrintFilter(importlib.abc.MetaPathFinder):
    """mujoco-mjx prints `Failed to import warp: No module named 'warp'` (and the same for
    mujoco_warp) on import when the optional NVIDIA Warp backend is not installed. Those two
    lines are dropped while mujoco.mjx.warp executes; any other output (a warp that is installed
    but broken, say) is passed on unchanged."""

    NAME = "mujoco.mjx.warp"

    def find_spec(self, fullname, path, target=None):
        if fullname != self.NAME:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return None
        inner = spec.loader
        original_exec = inner.exec_module

        def exec_module(module):
            captured, real = io.StringIO(), sys.stdout
            sys.stdout = captured
            try:
                original_exec(module)
            finally:
                sys.stdout = real
                kept = [line for line in captured.getvalue().splitlines(keepends=True)
                        if not _WARP_ABSENT.match(line)]
                real.write("".join(kept))

        inner.exec_module = exec_module
        return spec


def quiet() -> None:
    """Call once, before jax, TensorFlow or mujoco are imported (idempotent)."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # TensorFlow / XLA C++ INFO lines
    if not any(isinstance(f, _WarpPrintFilter) for f in sys.meta_path):
        sys.meta_path.insert(0, _WarpPrintFilter())
    _absl_warnings_only()


def _absl_warnings_only() -> None:
    """absl routes Python logging (Orbax's per-file INFO, jax's backend probing) through its
    handler; keep WARNING and up, unless the user asked for more with -v/--verbosity."""
    if any(re.match(r"^--?(v|verbosity)(=|$)", a) for a in sys.argv[1:]):
        return
    try:
        from absl import logging as absl_logging
    except ImportError:
        return
    absl_logging.set_verbosity(absl_logging.WARNING)


# ----------------------------------------------------------------------------- one-line errors


def debug_requested(argv=None) -> bool:
    argv = sys.argv if argv is None else argv
    if os.environ.get("EVLA_DEBUG", "").strip().lower() not in ("", "0", "false", "no"):
        return True
    return any(a in ("--debug", "--debug=true", "--debug=True", "--debug=1") for a in argv[1:])


def is_project_error(e: BaseException) -> bool:
    """An error this project raised on purpose: one of the types it raises with a message
    (ValueError, KeyError, OSError, RuntimeError and their subclasses such as CheckpointError
    and LinkLost), raised from a line of this project's code."""
    if not isinstance(e, _USER_ERRORS) or isinstance(e, _NOT_USER_ERRORS):
        return False
    tb, last = e.__traceback__, None
    while tb is not None:
        last, tb = tb, tb.tb_next
    return last is not None and last.tb_frame.f_code.co_filename.startswith(_OURS)


def one_line(e: BaseException) -> str:
    msg = e.args[0] if isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str) else str(e)
    return " ".join(part.strip() for part in msg.splitlines() if part.strip()) or type(e).__name__


def say(prog: str, msg: str) -> None:
    sys.stdout.flush()
    print(f"{prog}: {msg}", file=sys.stderr, flush=True)


def _hard_exit(code: int) -> NoReturn:
    """Exit without waiting for worker threads (an XLA compile, a data loader) to finish:
    whatever had to be saved was saved before the interrupt was raised."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def run(fn: Callable[[], int | None], prog: str | None = None, argv=None) -> NoReturn:
    """sys.exit(fn()), with the project's errors as one line and Ctrl-C as one line."""
    prog = prog or os.path.basename(sys.argv[0] or "evla")
    debug = debug_requested(argv)
    try:
        code = fn()
    except SystemExit:
        raise
    except KeyboardInterrupt as e:  # training.console.TrainingInterrupted says what was saved
        if debug:
            traceback.print_exc()
        say(prog, one_line(e) if str(e) else "interrupted (Ctrl-C); nothing was saved")
        _hard_exit(INTERRUPTED)
    except Exception as e:
        if debug or not is_project_error(e):
            raise
        say(prog, f"error: {one_line(e)}  [--debug shows the traceback]")
        sys.exit(1)
    sys.exit(code or 0)


def run_absl(main: Callable[[list], int | None], prog: str | None = None) -> NoReturn:
    """`run` around absl's app.run(main): errors raised while the flags (and the --config
    file) are parsed are caught too; absl's INFO logs are turned off after parsing."""
    from absl import app

    def wrapped(argv):
        _absl_warnings_only()  # parsing the flags reset absl's verbosity to INFO
        return main(argv)

    run(lambda: app.run(wrapped), prog)


_HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def host_devices(n: int) -> bool:
    """Ask XLA for `n` CPU devices (train.host_devices): XLA:CPU runs most of a small model's
    ops on one thread, so a CPU-only run with n = cores runs n batch shards side by side.
    Only the CPU platform is affected (a GPU or TPU stays the default backend). Must run before
    JAX creates its backends; an explicit XLA_FLAGS setting wins. Returns whether it was set."""
    n = int(n)
    if n < 0:
        raise ValueError(f"train.host_devices={n}: use 0 (XLA's default: one CPU device) or a count >= 1")
    flags = os.environ.get("XLA_FLAGS", "")
    if n <= 1 or _HOST_DEVICES_FLAG in flags:
        return False
    if "jax" in sys.modules:  # imported already (tests, notebooks): set only if no backend started
        try:
            from jax._src import xla_bridge

            if xla_bridge.backends_are_initialized():
                return False  # too late for this process: one CPU device stays
        except (ImportError, AttributeError):
            pass
    os.environ["XLA_FLAGS"] = f"{flags} {_HOST_DEVICES_FLAG}={n}".strip()
    return True


def check_config_flag(argv=None, default: str | None = None, flag: str = "config") -> None:
    """Exit with one line if --config names a file that does not exist (ml_collections would
    raise a long OSError, after the imports)."""
    argv = sys.argv if argv is None else argv
    value = None
    for i, a in enumerate(argv[1:], start=1):
        if a.startswith(f"--{flag}="):
            value = a.split("=", 1)[1]
        elif a == f"--{flag}" and i + 1 < len(argv):
            value = argv[i + 1]
    given = value is not None
    value = value if given else default
    if not value:
        return
    path = value.split(":", 1)[0]
    if not os.path.isfile(path):
        prog = os.path.basename(argv[0] or "evla")
        where = "" if os.path.isabs(path) else f" (relative to {os.getcwd()})"
        hint = ("pass --config=configs/sim.py (variants :cpu, :gpu, :debug) or configs/libero.py:spatial"
                if given else "run from the repository root or pass --config=PATH/configs/sim.py")
        say(prog, f"error: no config file {path!r}{where}: {hint}")
        sys.exit(2)
