"""Run one test in a fresh Python process: for tests that create a real LIBERO / robosuite env,
whose OpenGL context (Mesa's EGL loads its own LLVM) makes a later import of torch's triton
segfault in the same process (seen in the suite: tests/weights after tests/evaluation/test_libero_expert).

    def test_x():
        if in_subprocess(__file__, "test_x"):
            return            # the child ran the body and passed
        ...body...
"""

import os
import subprocess
import sys

_FLAG = "EVLA_TEST_ISOLATED"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def in_subprocess(test_file: str, name: str, timeout: int = 600) -> bool:
    """False inside the child (run the body); in the parent, run `test_file::name` in a child
    pytest and return True once it passed (its output is shown when it fails)."""
    if os.environ.get(_FLAG) == "1":
        return False
    node = f"{os.path.relpath(test_file, ROOT)}::{name}"
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "", node],
                       cwd=ROOT, capture_output=True, text=True, timeout=timeout, env={**os.environ, _FLAG: "1"})
    assert p.returncode == 0, f"{node} failed in its own process:\n{p.stdout[-3000:]}\n{p.stderr[-2000:]}"
    assert " passed" in p.stdout and " skipped" not in p.stdout, p.stdout[-1000:]
    return True
