"""The suite's CI rules (tests/conftest.py, tests/require.py) on a throwaway test folder, run in a
subprocess with and without CI=true: under CI every skip but a `gpu` one fails and names its reason."""

import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

CASES = {
    "conftest.py": "from tests.require import *  # noqa: F401,F403  (the suite's hooks; no JAX)\n",
    "test_cases.py": '''
        import pytest
        from tests.require import require, require_modules

        def test_passes():
            assert True

        def test_plain_skip():
            pytest.skip("plain-skip-reason")

        @pytest.mark.skipif(True, reason="skipif-reason")
        def test_skipif():
            pass

        def test_helper():
            require(False, "helper-reason: apt-get install something")

        def test_broken_import():
            require_modules("evla_no_such_module_xyz")

        @pytest.mark.requires("evla_no_such_module_xyz")
        def test_marker():
            pass

        @pytest.mark.gpu
        def test_gpu():
            pass

        @pytest.mark.xfail(reason="known", strict=True)
        def test_xfail():
            assert False
    ''',
    "test_module_skip.py": '''
        import pytest
        pytest.importorskip("evla_no_such_module_xyz")

        def test_never():
            pass
    ''',
}


def _start(tmp_path, ci: bool):
    for name, text in CASES.items():
        (tmp_path / name).write_text(textwrap.dedent(text))
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "PYTEST_ADDOPTS")}
    env.update(PYTHONPATH=ROOT + os.pathsep + env.get("PYTHONPATH", ""), JAX_PLATFORMS="cpu")
    if ci:
        env["CI"] = "true"
    xml = tmp_path / "out.xml"
    return xml, subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs",
                                  "--continue-on-collection-errors", f"--junitxml={xml}", str(tmp_path)],
                                 cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(xml, proc):
    out, _ = proc.communicate(timeout=300)
    r = subprocess.CompletedProcess(proc.args, proc.returncode, out)
    cases = {}
    for tc in ET.parse(xml).getroot().iter("testcase"):
        kids = [c.tag for c in tc]
        outcome = next((k for k in ("failure", "error", "skipped") if k in kids), "passed")
        cases[tc.get("name") or tc.get("classname")] = outcome
    return r, cases


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    started = {ci: _start(tmp_path_factory.mktemp(f"ci{int(ci)}"), ci) for ci in (False, True)}  # in parallel
    return {ci: _finish(*p) for ci, p in started.items()}


SKIPPING = ["test_plain_skip", "test_skipif", "test_helper", "test_broken_import", "test_marker"]


def test_outside_ci_tools_skip(runs):
    r, cases = runs[False]
    assert r.returncode == 0, r.stdout[-3000:]
    assert cases["test_passes"] == "passed" and cases["test_xfail"] == "skipped"  # junit: xfail is a skip
    for name in SKIPPING + ["test_gpu"]:
        assert cases[name] == "skipped", (name, cases)
    assert "helper-reason" in r.stdout and "evla_no_such_module_xyz does not import" in r.stdout


def test_under_ci_every_skip_but_gpu_fails(runs):
    r, cases = runs[True]
    assert r.returncode == 1, r.stdout[-3000:]
    assert cases["test_passes"] == "passed" and cases["test_gpu"] == "skipped"
    for name in SKIPPING:
        assert cases[name] in ("failure", "error"), (name, cases)
    out = r.stdout
    for reason in ("plain-skip-reason", "skipif-reason", "helper-reason", "ModuleNotFoundError"):
        assert reason in out, reason
    assert "test_module_skip.py skipped at import under CI=true" in out  # a module-level skip too
    assert "CI=true" in out
