"""train.host_devices: the XLA flag that splits a CPU host into several devices (evla_jax.cli)."""

import os
import subprocess
import sys

import pytest

from evla_jax import cli

CHILD = """
import os, sys
from evla_jax import cli
print(cli.host_devices(int(sys.argv[1])))
import jax
print(len(jax.devices("cpu")))
"""


@pytest.mark.parametrize("n, set_, devices", [(2, True, 2), (1, False, 1), (0, False, 1)])
def test_host_devices_before_jax_starts(n, set_, devices):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", CHILD, str(n)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == [str(set_), str(devices)]


def test_host_devices_leaves_a_started_backend_and_explicit_flags_alone(monkeypatch):
    import jax

    jax.devices()  # this test process's backend has started: too late to change
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert cli.host_devices(4) is False and "XLA_FLAGS" not in os.environ
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    assert cli.host_devices(4) is False
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3"
    with pytest.raises(ValueError, match="host_devices=-1"):
        cli.host_devices(-1)
