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
