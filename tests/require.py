"""Skips that cannot hide breakage: the one place that decides whether a missing tool SKIPS a test
(a developer machine without it) or FAILS it (CI, which installs every tool: `CI=true`).

    from tests.require import require, require_modules, skip_or_fail
    require(shutil.which("gcc"), "host gcc is missing: apt-get install gcc")
    (torch,) = require_modules("torch")                 # inside a test or a fixture
    pytestmark = pytest.mark.requires("torch", "timm")  # a whole module (checked per test, at setup)

`require_modules` catches every exception of the import, not only ImportError: a broken install
(torchvision beside the wrong torch raises RuntimeError / AttributeError) must not read as
"not installed".

The pytest hooks at the bottom (imported by tests/conftest.py) apply the `requires` and `gpu`
markers and, as a net under all of this, turn ANY other skip, of a test or of a whole module,
into a failure that names the skip's reason under CI=true. Tests marked `gpu` are the one
exception: they need an accelerator CI does not have (CI deselects them anyway), and run only
with EVLA_TEST_GPU=1 on a machine where JAX sees a GPU. This file imports no JAX (the hooks are
tested in a subprocess: tests/meta/test_ci_skips.py); it decides skip vs fail, nothing else.
"""

from __future__ import annotations

import importlib
import os

import pytest

#: the PyTorch oracle of the parity tests (the `test` extra of pyproject.toml)
TORCH_ORACLE = ("torch", "torchvision", "timm", "transformers")


def in_ci() -> bool:
    """True where CI runs the suite (`CI=true`, as CI services and .ci/run set it)."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def skip_or_fail(reason: str, *, env: str | None = None):
    """Skip the current test (or module) with `reason`; fail instead under CI=true, or where the
    environment variable `env` is "1" (e.g. EVLA_REQUIRE_FIRMWARE_TOOLS, set by scripts/test.sh)."""
    if in_ci() or (env is not None and os.environ.get(env) == "1"):
        why = "CI=true" if in_ci() else f"{env}=1"
        pytest.fail(f"{reason}\n({why}: the tool is meant to be installed here, so this is a failure, not a skip)",
                    pytrace=False)
    pytest.skip(reason, allow_module_level=True)


def require(condition, reason: str, *, env: str | None = None):
    """skip_or_fail(reason) unless `condition` is truthy."""
    if not condition:
        skip_or_fail(reason, env=env)


def require_modules(*names: str, hint: str = "pip install -e '.[test]'") -> list:
    """Import each module; skip_or_fail naming the first that does not import (and why).
    Returns the modules."""
    mods = []
    for name in names:
        try:
            mods.append(importlib.import_module(name))
        except Exception as e:  # noqa: BLE001 - a broken import must not pass for a missing one
            skip_or_fail(f"{name} does not import ({type(e).__name__}: {str(e)[:300]}): {hint}")
    return mods


# --------------------------------------------------------------------------- pytest hooks

GPU_HINT = "needs a GPU: run `EVLA_TEST_GPU=1 python -m pytest -m gpu` on a GPU machine"


def _has_gpu() -> bool:
    if os.environ.get("EVLA_TEST_GPU") != "1":  # tests/conftest.py pins JAX to the CPU then
        return False
    import jax

    try:
        return bool(jax.devices("gpu"))
    except RuntimeError:
        return False


def pytest_configure(config):
    config.addinivalue_line("markers", "requires(*modules): modules that must import (skip here, fail in CI)")


def pytest_runtest_setup(item):
    if item.get_closest_marker("gpu") is not None and not _has_gpu():
        pytest.skip(GPU_HINT)
    for mark in item.iter_markers("requires"):
        require_modules(*mark.args)


def _reason(longrepr) -> str:
    return longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    rep = yield
    if rep.skipped and not hasattr(rep, "wasxfail") and in_ci() and item.get_closest_marker("gpu") is None:
        rep.outcome = "failed"
        rep.longrepr = (f"skipped under CI=true, where every selected test must run: {_reason(rep.longrepr)}\n"
                        "(fix the cause; a test that may legitimately not run in CI is marked slow or gpu)")
    return rep


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector):
    rep = yield
    if rep.outcome == "skipped" and in_ci():
        rep.outcome = "failed"
        rep.longrepr = f"{collector.nodeid} skipped at import under CI=true: {_reason(rep.longrepr)}"
    return rep


# --------------------------------------------------------------------------- after the run

def skipped_in_junit(path: str) -> list[str]:
    """"classname::name: message" of every skipped test case of a pytest junit XML report (xfails,
    which junit also writes as skips, left out)."""
    import xml.etree.ElementTree as ET

    return [f"{tc.get('classname')}::{tc.get('name')}: {s.get('message', '')}"
            for tc in ET.parse(path).getroot().iter("testcase")
            for s in tc.findall("skipped") if s.get("type") != "pytest.xfail"]


if __name__ == "__main__":  # python -m tests.require JUNIT.xml: scripts/test.sh's check under CI=true
    import sys

    found = skipped_in_junit(sys.argv[1])
    if found:
        print(f"{len(found)} test(s) skipped under CI=true, where every selected test must run:", *found,
              sep="\n  ", file=sys.stderr)
    sys.exit(1 if found else 0)
