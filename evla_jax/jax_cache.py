"""JAX's persistent XLA compilation cache, switched on once per process, and a compile counter.

  jax_cache.enable(workdir=None, on=None) -> the cache folder, or None (off)
  with jax_cache.CompileCounter() as c: ...; c.compiles, c.hits, c.by_name

A second run of the same program (same jax / jaxlib, same device, same shapes) then loads its
executables from the folder instead of compiling them: the MJX rollout program costs a minute of
compile on an H100 (benchmarks/results, 2026-12-25), the cache turns that into a read.

Where: `EVLA_JAX_CACHE` decides first: "0" / "off" switches the cache off, "1" / "on" on at the
default folder, any other value is the folder. Else `on` (True / False) decides; else (None) it
is on where the default backend is an accelerator and off on the CPU. The folder is
`<workdir>/xla_cache` when a workdir is given, else `$XDG_CACHE_HOME/evla_jax/xla` (default
`~/.cache/evla_jax/xla`). Every entry is cached (no minimum compile time), so a second run
compiles nothing. JAX reads the folder's setting at its first compile after it is set; calling
`enable` again with another folder in the same process changes nothing (the first one stays).

The cache is trusted code: never point it at a folder others can write. This module only sets
JAX options and counts JAX's monitoring events; it compiles nothing itself.
"""

from __future__ import annotations

import collections
import os

import jax

ENV = "EVLA_JAX_CACHE"
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # also fires on a cache hit
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_state = {"dir": None}


def default_dir(workdir: str | None = None) -> str:
    if workdir:
        return os.path.join(os.path.abspath(workdir), "xla_cache")
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "evla_jax", "xla")


def _decide(workdir, on):
    env = os.environ.get(ENV, "").strip()
    if env.lower() in ("0", "off", "false", "no"):
        return None
    if env.lower() in ("1", "on", "true", "yes"):
        return default_dir(workdir)
    if env:
        return os.path.abspath(os.path.expanduser(env))
    if on is None:
        on = jax.default_backend() != "cpu"
    if on not in (True, False):
        raise ValueError(f"on={on!r}: use True, False or None (on for accelerators, off on the CPU)")
    return default_dir(workdir) if on else None


def enable(workdir: str | None = None, on: bool | None = None) -> str | None:
    """Switch the persistent compilation cache on (module docstring: where, and when it is on);
    returns the folder in use, or None when it stays off. Idempotent."""
    if _state["dir"]:
        return _state["dir"]
    path = _decide(workdir, on)
    if path is None:
        return None
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # -1: every entry
    _state["dir"] = path
    return path


def cache_dir() -> str | None:
    """The folder `enable` set in this process (None: not enabled here)."""
    return _state["dir"]


class CompileCounter:
    """Counts XLA compiles while active (as a context manager, or between start() and stop()):
    `events` backend-compile events, `hits` of them served by the persistent cache, `compiles` =
    events - hits (real compiles), `seconds` their time; `by_name` {jitted function name: events}.
    jax.monitoring has no unregister: one listener per process dispatches to the active counters."""

    _active: list = []
    _installed = False

    def __init__(self):
        self.events = self.hits = 0
        self.seconds = 0.0
        self.by_name: dict = collections.Counter()

    @property
    def compiles(self) -> int:
        return self.events - self.hits

    @classmethod
    def _install(cls):
        if not cls._installed:
            jax.monitoring.register_event_duration_secs_listener(cls._on_duration)
            jax.monitoring.register_event_listener(cls._on_event)
            cls._installed = True

    @classmethod
    def _on_duration(cls, event, duration, **kw):
        if event == BACKEND_COMPILE_EVENT:
            for c in cls._active:
                c.events += 1
                c.seconds += float(duration)
                c.by_name[str(kw.get("fun_name", "?"))] += 1

    @classmethod
    def _on_event(cls, event, **kw):
        if event == CACHE_HIT_EVENT:
            for c in cls._active:
                c.hits += 1

    def start(self):
        self._install()
        self._active.append(self)
        return self

    def stop(self):
        if self in self._active:
            self._active.remove(self)
        return self

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def compiles_of(self, name_part: str) -> int:
        """Backend-compile events (hits included) of jitted functions whose name contains name_part."""
        return sum(v for k, v in self.by_name.items() if name_part in k)
