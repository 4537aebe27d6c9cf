"""What every command-line entry point shares. Imported FIRST by train.py, eval.py,
deploy/run_arm.py, `python -m evla_jax.sim.collect` and `python -m evla_jax.export`:

  quiet()               start-up noise off, real warnings kept: TensorFlow's C++ INFO logs,
                        mujoco-mjx's `Failed to import warp` prints (only the lines that say the
                        optional `warp` package is absent), absl/Orbax/jax INFO logs (WARNING and
                        above still show)
  run(fn, prog)         runs an entry point: this project's own errors become ONE line on stderr
                        naming the problem and the fix (exit 1, without the interpreter's noisy
                        teardown), Ctrl-C one line (exit 130);
                        `--debug` or EVLA_DEBUG=1 shows the traceback instead. Errors raised
                        outside this project's code (bugs, library failures) keep their traceback.
  run_absl(main, prog)  the same around absl's app.run (INFO logs off once the flags are parsed)
  check_config_flag()   a missing --config file, a bad variant, an unknown or unparsable
                        --config.FIELD=VALUE override: one line (exit 2) before the slow imports;
                        list fields accept a Python literal string (register_list_parser)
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
        # exit without the interpreter's shutdown: a failed Orbax/TensorStore read leaves callbacks
        # that print hundreds of "Event loop is closed" tracebacks while Python tears down
        _hard_exit(1)
    sys.exit(code or 0)


USAGE = 2  # bad command-line input (a flag, a config file, an override), as argparse uses


def run_absl(main: Callable[[list], int | None], prog: str | None = None) -> NoReturn:
    """`run` around absl's app.run(main): errors raised while the flags (and the --config
    file) are parsed are caught too (one line, exit 2, instead of absl's FATAL block); absl's
    INFO logs are turned off after parsing."""
    from absl import app, flags

    prog = prog or os.path.basename(sys.argv[0] or "evla")
    register_list_parser()

    def parse(argv):
        try:
            return flags.FLAGS(argv)
        except flags.Error as e:
            if debug_requested(argv):
                raise
            say(prog, f"error: {one_line(e)} (--helpshort lists the flags)")
            sys.exit(USAGE)

    def wrapped(argv):
        _absl_warnings_only()  # parsing the flags reset absl's verbosity to INFO
        return main(argv)

    run(lambda: app.run(wrapped, flags_parser=parse), prog)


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


def _flag_value(argv, flag):
    value = None
    for i, a in enumerate(argv[1:], start=1):
        if a.startswith(f"--{flag}="):
            value = a.split("=", 1)[1]
        elif a == f"--{flag}" and i + 1 < len(argv):
            value = argv[i + 1]
    return value


def check_config_flag(argv=None, default: str | None = None, flag: str = "config") -> None:
    """Exit with one line (status 2) if --config names a file that does not exist or a variant
    its get_config refuses, or if a --config.FIELD=VALUE override names no field of that config
    or a value of the wrong type. ml_collections would say each after the imports, in a FATAL
    block around a traceback; here it is said before them. Nothing is written."""
    argv = sys.argv if argv is None else argv
    value = _flag_value(argv, flag)
    given = value is not None
    value = value if given else default
    prog = os.path.basename(argv[0] or "evla")
    overrides = config_overrides(argv, flag)
    if not value:
        if overrides:
            say(prog, f"error: {overrides[0][0]} overrides a field of --{flag}, but no --{flag}=FILE is "
                      f"given: pass --{flag}=configs/sim.py (or the run's config) before it")
            sys.exit(USAGE)
        return
    path = value.split(":", 1)[0]
    if not os.path.isfile(path):
        where = "" if os.path.isabs(path) else f" (relative to {os.getcwd()})"
        hint = ("pass --config=configs/sim.py (variants :cpu, :gpu, :debug) or configs/libero.py:spatial"
                if given else "run from the repository root or pass --config=PATH/configs/sim.py")
        say(prog, f"error: no config file {path!r}{where}: {hint}")
        sys.exit(USAGE)
    try:
        config = load_config(value)
        for arg, field, text in overrides:
            apply_override(config, field, text, arg)
    except ConfigError as e:
        if debug_requested(argv):
            raise
        say(prog, f"error: {e}")
        sys.exit(USAGE)


class ConfigError(ValueError):
    """A --config file, variant or override that cannot be used (the message says which and why)."""


def config_overrides(argv, flag: str = "config") -> list[tuple[str, str, str]]:
    """(the argument as typed, field path, value text) of each --config.FIELD=VALUE (or
    --config.FIELD VALUE) in argv."""
    out = []
    args = list(argv[1:])
    for i, a in enumerate(args):
        m = re.match(rf"^--{re.escape(flag)}\.([^=]+)(=(.*))?$", a, re.S)
        if not m:
            continue
        if m.group(2) is not None:
            out.append((a, m.group(1), m.group(3)))
        elif i + 1 < len(args) and not args[i + 1].startswith("--"):
            out.append((f"{a} {args[i + 1]}", m.group(1), args[i + 1]))
        else:  # --config.flag alone: a boolean set to true (absl's syntax)
            out.append((a, m.group(1), "true"))
    return out


def load_config(value: str):
    """The ConfigDict of `path[:variant]` (get_config(variant)), as ml_collections loads it."""
    import importlib.util

    path, _, variant = value.partition(":")
    name = "_evla_config_" + re.sub(r"\W", "_", os.path.abspath(path))
    try:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except Exception as e:  # a config file that does not import
        raise ConfigError(f"--config={value}: {path} does not load ({type(e).__name__}: {one_line(e)}): "
                          f"fix the file or pass another --config") from e
    if not hasattr(module, "get_config"):
        raise ConfigError(f"--config={value}: {path} defines no get_config(): pass a config file such as "
                          f"configs/sim.py")
    try:
        return module.get_config(variant) if variant else module.get_config()
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--config={value}: {one_line(e)} (the variant follows the ':')") from e


def _fields(node) -> str:
    keys = sorted(node.keys()) if hasattr(node, "keys") else []
    return ", ".join(keys[:40]) + (" ..." if len(keys) > 40 else "")


def apply_override(config, field: str, text: str, arg: str | None = None) -> None:
    """Set `config.<field>` from the command-line text, parsed by the field's type (bool, int,
    float, str, list/tuple: a Python literal such as "[('lerobot:/data/x', 1.0)]"). Raises
    ConfigError naming the argument, the field and the fix."""
    from ml_collections import config_dict

    arg = arg or f"--config.{field}={text}"
    parts = field.split(".")
    node = config
    for depth, key in enumerate(parts):
        if not isinstance(node, config_dict.ConfigDict) or key not in node:
            where = ".".join(parts[:depth]) or "the config"
            what = "section" if depth < len(parts) - 1 else "field"
            raise ConfigError(f"{arg}: no {what} {key!r} in {where} (its fields: {_fields(node)}); check "
                              f"the spelling")
        if depth < len(parts) - 1:
            node = node[key]
    key = parts[-1]
    current = node[key]
    try:
        kind = node.get_type(key)
    except Exception:
        kind = type(current)
    value = parse_value(text, kind, current, arg, field)
    try:
        node[key] = value
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{arg}: {field} cannot take {value!r} ({one_line(e)})") from e


def parse_value(text: str, kind, current, arg: str, field: str):
    """Command-line text -> a value of the field's type (see apply_override)."""
    import ast

    from absl import flags
    from ml_collections import config_dict

    def literal():
        try:
            return ast.literal_eval(text)
        except (ValueError, SyntaxError) as e:
            why = (f"SyntaxError: {e.msg}" if isinstance(e, SyntaxError) else
                   "not a literal: quote the strings inside it")
            raise ConfigError(f"{arg}: {field} holds a {type(current).__name__}: pass a Python literal, "
                              f"e.g. --config.{field}=\"{current!r}\" ({why})") from None

    if kind in (list, tuple):
        value = literal()
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{arg}: {field} is a {kind.__name__}, got {type(value).__name__} {value!r}: "
                              f"quote a list, e.g. --config.{field}=\"{current!r}\"")
        return kind(value)
    if isinstance(kind, type) and issubclass(kind, config_dict.ConfigDict):
        raise ConfigError(f"{arg}: {field} is a section (its fields: {_fields(current)}): override one of "
                          f"its fields, e.g. --config.{field}.FIELD=VALUE")
    parsers = {bool: flags.BooleanParser(), int: flags.IntegerParser(), float: flags.FloatParser()}
    if kind is bool and text.strip().lower() not in ("true", "false", "t", "f", "1", "0"):
        raise ConfigError(f"{arg}: {field} takes a bool: pass True or False, e.g. --config.{field}={not current}")
    if kind in parsers:
        try:
            return parsers[kind].parse(text)
        except ValueError as e:
            article = "an" if kind.__name__[0] in "aeiou" else "a"
            raise ConfigError(f"{arg}: {field} takes {article} {kind.__name__} ({one_line(e)}), e.g. "
                              f"--config.{field}={current}") from e
    if kind is str or current is not None:
        return text
    try:  # a field that is None now and untyped: a literal if it reads as one, else the text
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


class _ListParser:
    """ml_collections' parser for list-valued config fields (it has none: "Type <class 'list'> ...
    is not supported for overriding"): a Python literal list or tuple, e.g.
    --config.data.datasets="[('lerobot:/data/so101_pick', 1.0)]"."""

    def parse(self, argument):
        import ast

        if isinstance(argument, (list, tuple)):
            return list(argument)
        try:
            value = ast.literal_eval(argument)
        except (ValueError, SyntaxError) as e:
            raise ValueError(f"{argument!r} is not a Python literal list ({type(e).__name__})") from None
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{argument!r} is a {type(value).__name__}, not a list")
        return list(value)

    def flag_type(self):
        return "list"


def register_list_parser() -> None:
    """Let --config.FIELD=VALUE set list fields (idempotent)."""
    try:
        from absl import flags
        from ml_collections.config_flags import config_flags
    except ImportError:
        return
    if list in config_flags._FIELD_TYPE_TO_PARSER:
        return

    class ListParser(_ListParser, flags.ArgumentParser):
        pass

    config_flags.register_flag_parser_for_type(list, ListParser())


def check_workdir(path: str, flag: str = "--config.workdir") -> None:
    """Refuse a run folder that is a file, or lies under one, before any work (data collection,
    statistics, compiling) has started: ValueError naming it and the fix."""
    p = os.path.abspath(os.path.expanduser(str(path)))
    probe = p
    while probe and not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if os.path.exists(probe) and not os.path.isdir(probe):
        what = "is a file" if probe == p else f"lies under {probe}, which is a file"
        raise ValueError(f"{flag}={path} {what}, not a folder: pass a folder for the run's checkpoints "
                         f"and reports (e.g. {flag}=runs/my_run)")
