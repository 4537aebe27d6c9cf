"""Suite-wide settings: CPU only (unless EVLA_TEST_GPU=1, for the `gpu` tests on a GPU machine), a
persistent XLA compilation cache so that the many small jitted programs the tests build (same HLO,
new Python closures) compile once per machine, and the rules that keep CI from going quiet
(tests/require.py):

  * `@pytest.mark.requires("torch", ...)`: the modules must import (skip here, fail under CI=true);
  * `@pytest.mark.gpu`: skipped unless EVLA_TEST_GPU=1 and JAX sees a GPU; the one skip CI allows
    (CI deselects them: -m "not slow and not gpu");
  * under CI=true every other skip, of a test or of a whole module, is turned into a failure that
    names the skip's reason: CI installs every tool, so a skip there means something broke.
"""

import os

if os.environ.get("EVLA_TEST_GPU") != "1":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax  # noqa: E402

from tests.require import (  # noqa: E402,F401  (the CI rules: hooks pytest finds by name here)
    pytest_configure,
    pytest_make_collect_report,
    pytest_runtest_makereport,
    pytest_runtest_setup,
)

_CACHE = os.environ.get("EVLA_TEST_JAX_CACHE", os.path.join("/tmp", "evla_jax_test_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import pytest  # noqa: E402

_GL_VARS = ("MUJOCO_GL", "PYOPENGL_PLATFORM")


@pytest.fixture(autouse=True)
def _restore_gl_environment():
    """The headless-GL choice a test makes (evaluation/libero.py check_gl sets MUJOCO_GL and
    PYOPENGL_PLATFORM in os.environ) stays inside that test: later tests' subprocesses (the OpenGL
    render parity, LIBERO in its own process) would otherwise inherit it."""
    before = {k: os.environ.get(k) for k in _GL_VARS}
    yield
    for k, v in before.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
