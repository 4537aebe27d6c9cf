"""Which checkpoint step is restored (issue 45): by default the NEWEST of the steps kept on disk
(several are kept here: with one step the oldest is the newest, and restoring the oldest went
unnoticed); a newest step whose files were truncated is skipped, in one stderr line naming it and
why, and the run resumes from the newest complete one (moved aside, never deleted); eval/export
(restore_policy) say it in one line with the --step that would work; exporting such a checkpoint
prints that one line and nothing else (no "Event loop is closed" tracebacks at exit)."""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from evla_jax.checkpoints import CheckpointError, Checkpointer, restore_policy

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def files_under(folder) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def truncate_arrays(step_dir: str) -> None:
    """Cut every array data file of a step's state/ item to half (a copy that stopped early)."""
    victims = [p for p in glob.glob(os.path.join(step_dir, "state", "**", "*"), recursive=True)
               if os.path.isfile(p) and os.sep + "d" + os.sep in p]
    assert victims, os.listdir(os.path.join(step_dir, "state"))
    for p in victims:
        with open(p, "r+b") as f:
            f.truncate(os.path.getsize(p) // 2)


def _save_steps(directory, steps, owner=False):
    ck = Checkpointer(directory, max_to_keep=5, async_save=False, cleanup_partial=owner)
    for s in steps:
        ck.save(s, {"w": np.full(4, float(s), np.float32)}, config={"marker": s}, data_position={"position": s},
                force=True)
    return ck


ABSTRACT = {"w": jax.ShapeDtypeStruct((4,), np.float32, sharding=jax.sharding.SingleDeviceSharding(jax.devices()[0]))}


def test_the_default_step_is_the_newest_of_several(tmp_path):
    """Bug guarded: the default step resolving to the oldest kept step (min instead of max)."""
    ck = _save_steps(str(tmp_path / "ck"), [1, 2, 3])
    assert sorted(ck.all_steps()) == [1, 2, 3]
    out = ck.restore(ABSTRACT)
    np.testing.assert_array_equal(np.asarray(out["state"]["w"]), np.full(4, 3.0))
    assert out["data"]["position"] == 3 and ck.restore_metadata()["config"]["marker"] == 3
    assert ck.restore(ABSTRACT, step=1)["data"]["position"] == 1  # an explicit step is that step
    ck.close()


def _model_steps(directory, steps):
    """Checkpoints as train.py writes their weights (trainable / frozen of the debug model), the
    weights of step s all equal to s."""
    from flax import nnx

    from evla_jax.models.config import get_model_config
    from evla_jax.models.lora import trainable_filter

    cfg = get_model_config("debug")
    _, trainable, frozen = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))), trainable_filter(cfg), ...)
    ck = Checkpointer(directory, max_to_keep=5, async_save=False)
    for s in steps:
        fill = lambda x, s=s: np.full(x.shape, s, x.dtype)  # noqa: E731
        ck.save(s, {"trainable": jax.tree_util.tree_map(fill, trainable), "frozen": jax.tree_util.tree_map(fill, frozen)},
                config={"model": {"size": "debug", "overrides": {}}}, force=True)
    ck.close()


def test_restore_policy_takes_the_newest_step_and_names_the_previous_one_when_it_is_truncated(tmp_path):
    d = str(tmp_path / "run" / "checkpoints")
    _model_steps(d, [1, 2])
    _, _, params, meta = restore_policy(str(tmp_path / "run"))
    assert meta["step"] == 2
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]
    assert leaves and all(np.all(x == 2) for x in leaves if x.dtype.kind == "f")
    truncate_arrays(os.path.join(d, "2"))
    before = files_under(tmp_path)
    with pytest.raises(CheckpointError) as e:
        restore_policy(str(tmp_path / "run"))
    msg = str(e.value)
    assert "step 2" in msg and "--step=1" in msg and len(msg) < 600, msg  # no TensorStore spec
    assert files_under(tmp_path) == before  # a reader moves and deletes nothing
    assert restore_policy(str(tmp_path / "run"), step=1)[3]["step"] == 1


def test_a_truncated_newest_step_is_skipped_in_one_line_and_set_aside(tmp_path, capfd):
    d = str(tmp_path / "ck")
    _save_steps(d, [1, 2]).close()
    truncate_arrays(os.path.join(d, "2"))
    reader = Checkpointer(d, async_save=False)  # eval / export: skip, but leave the folder alone
    assert reader.restore(ABSTRACT)["data"]["position"] == 1
    reader.close()
    assert os.path.isdir(os.path.join(d, "2"))
    owner = Checkpointer(d, async_save=False, cleanup_partial=True)  # the training run
    out = owner.restore(ABSTRACT)
    np.testing.assert_array_equal(np.asarray(out["state"]["w"]), np.full(4, 1.0))
    assert owner.all_steps() == [1] and owner.latest_step() == 1
    aside = glob.glob(os.path.join(d, "2.unreadable-*"))
    assert len(aside) == 1 and files_under(aside[0])  # kept, not deleted
    owner.save(2, {"w": np.zeros(4, np.float32)}, config={}, force=True)  # step 2 can be written again
    owner.close()
    err = [ln for ln in capfd.readouterr().err.splitlines() if "checkpoint step 2" in ln]
    assert len(err) == 2, err  # one line per restore that skipped it
    assert all("unreadable" in ln and "using step 1" in ln and len(ln) < 600 for ln in err)
    assert "moved to" in err[1] and "moved to" not in err[0]


@pytest.mark.slow  # two train-step compiles (about 3 minutes on the 2-core VM)
def test_training_resumes_from_the_newest_complete_step(tmp_path, capfd):
    """trainer.run (what train.py runs) on a workdir whose newest of two steps is truncated."""
    from evla_jax.training import trainer
    from tests.training.configs_for_tests import debug_config

    cfg = debug_config(str(tmp_path / "run"), steps=2, batch_size=2)  # test_learning_glue's program
    cfg.train.save_every = 1
    logs = []
    trainer.run(cfg, progress=False, log=logs.append)
    d = os.path.join(str(tmp_path / "run"), "checkpoints")
    assert sorted(int(n) for n in os.listdir(d) if n.isdigit()) == [1, 2]
    truncate_arrays(os.path.join(d, "2"))
    capfd.readouterr()
    cfg.train.steps = 3
    logs.clear()
    trainer.run(cfg, progress=False, log=logs.append)
    err = [ln for ln in capfd.readouterr().err.splitlines() if "checkpoint step 2" in ln]
    assert len(err) == 1 and "using step 1" in err[0], err
    assert any(f"resumed from {d} at micro-step 1" in ln for ln in logs), logs
    assert sorted(int(n) for n in os.listdir(d) if n.isdigit())[-1] == 3


def test_exporting_a_truncated_checkpoint_is_one_line_and_writes_nothing(tmp_path):
    run = tmp_path / "run"
    _model_steps(str(run / "checkpoints"), [3])
    for p in glob.glob(str(run / "checkpoints" / "3" / "state" / "**" / "manifest.ocdbt"), recursive=True):
        with open(p, "r+b") as f:  # the OCDBT manifests cut: TensorStore's reads fail asynchronously
            f.truncate(os.path.getsize(p) // 2)
    before = files_under(tmp_path)
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.pop("EVLA_DEBUG", None)
    p = subprocess.run([sys.executable, "-m", "evla_jax.export", f"--checkpoint={run}", f"--out={tmp_path}/x"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr[-2000:]
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr[-3000:]
    assert lines[0].startswith("evla_jax.export: error:") and "step 3" in lines[0] and "train it again" in lines[0]
    assert files_under(tmp_path) == before and not os.path.exists(tmp_path / "x")
