"""Killed training resumes exactly (issue 19), through tests/faults/kill_train.py: `kill -9` of
`python train.py --config=configs/sim.py:debug` aimed inside a step, inside an asynchronous
checkpoint save and while the data pipeline fills, then the same command again; the reruns
resume from the last complete checkpoint and end bit-identical to an uninterrupted run (TrainState
leaf by leaf, every logged loss row). CI: 2 kills; slow: 20. Plus the metrics file's trimming on
resume, in-process."""

from __future__ import annotations

import json
import os

import pytest

from tests.faults import kill_train as K

CACHE = os.environ.get("EVLA_TEST_JAX_CACHE", os.path.join("/tmp", "evla_jax_test_cache"))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """evla_sim_real_debug as the debug config reads it, written directly (no simulator run)."""
    from evla_jax.data.testing import make_fake_libero

    d = str(tmp_path_factory.mktemp("killdata"))
    make_fake_libero(d, K.DATASET, episodes=4, steps=[10, 12, 9, 11], image_size=56, wrist=False)
    return d


def _check(report, kills):
    assert report["failures"] == [], report["failures"]
    assert report["kills"] == kills
    assert sum(report["landed"].values()) >= kills  # every kill's landing place classified


def test_two_kills_then_an_exact_resume(tmp_path, data_dir):
    """One kill inside a train step, one inside an async checkpoint save; then to the end."""
    setup = K.Setup(str(tmp_path), steps=6, save_every=2, data=data_dir, cache=CACHE)
    report = K.campaign(setup, kills=2, kills_per_episode=2, seed=1, log=lambda s: None)
    _check(report, 2)
    assert report["aimed"] == {"step": 1, "save": 1}


@pytest.mark.slow
def test_twenty_kills_at_random_moments(tmp_path, data_dir):
    setup = K.Setup(str(tmp_path), steps=12, save_every=3, data=data_dir, cache=CACHE)
    report = K.campaign(setup, kills=20, kills_per_episode=5, seed=2, log=print)
    _check(report, 20)
    assert set(report["aimed"]) == set(K.KINDS)


def test_a_resumed_run_trims_the_metrics_rows_past_its_checkpoint(tmp_path):
    from evla_jax.training.trainer import _trim_metrics

    path = tmp_path / "metrics.jsonl"
    rows = [json.dumps({"step": s, "loss": 1.0 / s}) for s in range(1, 8)]
    path.write_text("\n".join(rows) + '\n{"step": 8, "lo')  # a row cut short by the kill
    _trim_metrics(str(path), 5)
    assert path.read_text().splitlines() == rows[:5]
    _trim_metrics(str(path), 0)  # a fresh start keeps nothing
    assert path.read_text() == "" and os.listdir(tmp_path) == ["metrics.jsonl"]


def test_landing_places_are_classified_from_the_probe_events():
    ev = [(0, "fill-begin", None), (1, "fill-end", None), (2, "step-begin", 1), (3, "step-end", 1),
          (4, "save-begin", 2), (5, "step-begin", 3), (6, "fill-begin", None)]
    assert K.classify(ev, partial_saves={2}) == ["inside step 3", "inside async checkpoint save",
                                                "while the data pipeline fills its buffer"]
    assert K.classify(ev[:1], set()) == ["while the data pipeline fills its buffer"]
    assert K.classify([], set()) == ["before the first step (startup, restore, compile)"]
    assert K.classify(ev[:4], set()) == ["between phases"]


def test_the_training_run_removes_what_killed_saves_left_and_readers_do_not(tmp_path):
    """A kill inside a save leaves `<step>.orbax-checkpoint-tmp-<t>` (half written) and perhaps a
    `dataset_statistics.json.tmp-<pid>`: never listed as a step; the training run's Checkpointer
    (cleanup_partial=True) removes them, a reader's (eval, export) leaves them alone."""
    import subprocess
    import sys

    import numpy as np

    from evla_jax.checkpoints import Checkpointer

    d = tmp_path / "checkpoints"
    ck = Checkpointer(str(d), async_save=False)
    ck.save(2, {"w": np.arange(3, dtype=np.float32)}, config={"model": {"size": "debug"}}, force=True)
    ck.close()
    half = d / "4.orbax-checkpoint-tmp-1797480000123456"
    (half / "state").mkdir(parents=True)
    (half / "state" / "manifest.ocdbt").write_bytes(b"\x00" * 7)  # cut short
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = d / f"dataset_statistics.json.tmp-{dead}"
    stale.write_text('{"partial": ')
    reader = Checkpointer(str(d), async_save=False)
    assert reader.latest_step() == 2 and reader.all_steps() == [2]  # the half step is not a step
    reader.close()
    assert half.exists() and stale.exists()
    owner = Checkpointer(str(d), async_save=True, cleanup_partial=True)
    assert owner.latest_step() == 2
    owner.close()
    assert not half.exists() and not stale.exists()
    assert sorted(p.name for p in d.iterdir()) == ["2"]
