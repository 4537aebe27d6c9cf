"""Sharded training equals single-device training; resume is exact; checkpoints move across meshes."""

import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from evla_jax.training import sharding as shd
from evla_jax.training import trainer
from evla_jax.checkpoints import Checkpointer, CheckpointError, abstract_with_shardings
from tests.training.configs_for_tests import debug_config

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def eight_device_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("md")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               EVLA_TEST_JAX_CACHE="/tmp/evla_jax_test_cache_8dev",
               JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    p = subprocess.run([sys.executable, "-m", "tests.training.multidevice_worker", str(out)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, p.stderr[-4000:]
    line = [l for l in p.stdout.splitlines() if l.startswith("RESULT")][-1]
    return out, json.loads(line[len("RESULT"):])


def test_2x4_mesh_matches_single_device(eight_device_run, tmp_path):
    _, res = eight_device_run
    single = trainer.run(debug_config(str(tmp_path / "single"), steps=3), progress=False,
                         log=lambda s: None)
    assert len(res["mesh2x4"]) == 3
    np.testing.assert_allclose(res["mesh2x4"], [h["loss"] for h in single["history"]],
                               rtol=2e-5, atol=2e-5)
    assert res["num_sharded_frozen"] > 0  # FSDP really split some base weights over 8 devices
    assert res["mesh2x4"][-1] < res["mesh2x4"][0]


def test_checkpoint_from_8_devices_restores_on_1(eight_device_run):
    out, res = eight_device_run
    cfg = debug_config(str(out / "mesh2x4"), steps=3)
    built = trainer.build(cfg, mesh=shd.make_mesh(1, 1))
    ckpt = Checkpointer(os.path.join(cfg.workdir, "checkpoints"))
    restored = ckpt.restore(abstract_with_shardings(built.state, built.state_shardings))
    state = restored["state"]
    assert int(state.step) == 3
    checksum = sum(np.asarray(x, np.float64).sum() for x in jax.tree_util.tree_leaves(state.trainable))
    np.testing.assert_allclose(checksum, res["checksum"], rtol=1e-6)
    assert restored["data"]["position"] == 3
    assert restored["config"]["model"]["size"] == "debug"


def test_resume_matches_uninterrupted(tmp_path):
    full = trainer.run(debug_config(str(tmp_path / "full"), steps=4), progress=False, log=lambda s: None)
    part = debug_config(str(tmp_path / "part"), steps=2)
    trainer.run(part, progress=False, log=lambda s: None)
    part.train.steps = 4
    resumed = trainer.run(part, progress=False, log=lambda s: None)
    a = [h["loss"] for h in full["history"]]
    b = [h["loss"] for h in resumed["history"]]
    assert b == a[2:]  # exactly, not approximately
    for x, y in zip(jax.tree_util.tree_leaves(full["state"].trainable),
                    jax.tree_util.tree_leaves(resumed["state"].trainable)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_missing_and_corrupt_checkpoints_are_clear_errors(tmp_path):
    cfg = debug_config(str(tmp_path / "run"), steps=1)
    res = trainer.run(cfg, progress=False, log=lambda s: None)
    built = res["built"]
    abstract = abstract_with_shardings(built.state, built.state_shardings)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Checkpointer(str(tmp_path / "empty")).restore(abstract)
    ckdir = os.path.join(cfg.workdir, "checkpoints")
    with pytest.raises(CheckpointError, match="no step 99"):
        Checkpointer(ckdir).restore(abstract, step=99)
    # Corrupt the array store of the saved state.
    state_dir = os.path.join(ckdir, "1", "state")
    for root, _, files in os.walk(state_dir):
        for f in files:
            path = os.path.join(root, f)
            with open(path, "r+b") as fh:
                fh.truncate(max(os.path.getsize(path) // 3, 0))
    with pytest.raises(CheckpointError, match="corrupt"):
        Checkpointer(ckdir).restore(abstract)


def test_a_failing_hook_leaves_the_checkpoint_of_its_step(tmp_path):
    """A hook (the closed-loop check, say) that raises at a save step: the checkpoint of that step
    is complete on disk, and the same command resumes from it."""
    cfg = debug_config(str(tmp_path / "run"), steps=4)
    cfg.train.save_every, cfg.train.async_save = 2, True  # the write still running when the hook fails

    def boom(built, state):
        if int(state.step) == 2:
            raise RuntimeError("evaluator broke")
        return {"x": 1.0}

    with pytest.raises(RuntimeError, match="evaluator broke"):
        trainer.run(cfg, progress=False, log=lambda s: None, hooks=((2, "check", boom),))
    ckpt = Checkpointer(os.path.join(cfg.workdir, "checkpoints"))
    assert ckpt.latest_step() == 2
    ckpt.close()
    resumed = trainer.run(cfg, progress=False, log=lambda s: None)
    assert [h["step"] for h in resumed["history"] if h.get("kind", "train") == "train"] == [3, 4]
