"""evla_jax.data.export_lerobot: our RLDS datasets written as LeRobotDatasets (v3.0).

References: the arrays make_fake_libero wrote (exact for numeric columns; frame codes in the red
channel for images), the RLDS loader's own batches, and LeRobot 0.6.1's reader, which read an
export of the same fake dataset in scripts/make_lerobot_fixtures.sh (its record is committed).
"""

import json
import os

import numpy as np
import pytest

from evla_jax.data import export_lerobot
from evla_jax.data.datasets import get_spec
from evla_jax.data.lerobot import LeRobotSource
from evla_jax.data.loader import make_dataset
from evla_jax.data.mixture import make_lerobot_dataset
from evla_jax.data.statistics import compute_statistics, statistics_of
from evla_jax.data.testing import make_fake_libero

RECORD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures", "lerobot",
                      "exported_read_by_lerobot.json")


@pytest.fixture(scope="module")
def exported(fake_sim, tmp_path_factory):
    return export_lerobot.export(fake_sim.path, str(tmp_path_factory.mktemp("lr") / "evla_sim_test"))


def test_export_holds_what_the_rlds_dataset_holds(fake_sim, exported):
    src = LeRobotSource(exported)
    rlds = get_spec("evla_sim_test")
    assert src.version == "v3.0" and src.spec.name == rlds.name
    for field in ("action_mode", "gripper_transform", "proprio_slices", "action_norm_mask", "action_dim"):
        assert getattr(src.spec, field) == getattr(rlds, field), field
    assert src.num_episodes == len(fake_sim.episodes)
    for e, want in enumerate(fake_sim.episodes):
        d = src.load(e)
        np.testing.assert_array_equal(d["action"], want["action"])
        np.testing.assert_array_equal(d["observation.state"], want["state"])
        np.testing.assert_array_equal(d["timestamp"], np.arange(len(want["action"]), dtype=np.float32) / 10)
        assert d["task"] == [want["instruction"]] * len(want["action"])
        red = d["observation.images.image"][..., 0].reshape(len(want["codes"]), -1).mean(1)
        np.testing.assert_allclose(red, want["codes"], atol=4.0)  # the right frame, codec loss only


def test_export_trains_as_the_rlds_dataset(fake_sim, exported):
    a = compute_statistics("evla_sim_test", fake_sim.data_dir, progress=False)
    b = statistics_of(LeRobotSource(exported), progress=False)
    for key in ("mean", "std", "min", "max", "q01", "q99"):
        np.testing.assert_allclose(getattr(b.action, key), getattr(a.action, key), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(getattr(b.proprio, key), getattr(a.proprio, key), rtol=1e-6, atol=1e-6)
    kw = dict(batch_size=4, chunk=4, seed=5, image_size=None, shuffle_buffer=6, prefetch=0)
    it_r, it_l = make_dataset("evla_sim_test", fake_sim.data_dir, **kw), make_lerobot_dataset(exported, **kw)
    for _ in range(5):  # the same stream: same episodes, steps, chunks; images up to codec loss
        r, lr = next(it_r), next(it_l)
        for key in ("episode_id", "step", "actions", "pad_mask", "proprio"):
            np.testing.assert_array_equal(lr[key], r[key])
        assert lr["instruction"] == r["instruction"]
        diff = np.abs(lr["image"].astype(np.int16) - r["image"].astype(np.int16))
        assert diff.mean() < 4.0, diff.mean()
    it_r.close()
    it_l.close()


def test_export_is_atomic(fake_sim, tmp_path, monkeypatch):
    out = str(tmp_path / "out")
    os.makedirs(out)
    with pytest.raises(FileExistsError, match="--overwrite"):
        export_lerobot.export(fake_sim.path, out)
    os.rmdir(out)

    def boom(*args, **kw):
        raise RuntimeError("disk full")

    monkeypatch.setattr(export_lerobot, "_write_meta", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        export_lerobot.export(fake_sim.path, out)
    assert os.listdir(tmp_path) == []  # neither the dataset nor its temporary folder


def test_lerobots_reader_read_our_export(tmp_path):
    """scripts/make_lerobot_fixtures.sh exported make_fake_libero(..., 'evla_sim_export', 2 x 10,
    32 px) and LeRobot 0.6.1's LeRobotDataset read it back: it saw what we wrote."""
    with open(RECORD) as f:
        rec = json.load(f)
    fake = make_fake_libero(str(tmp_path), "evla_sim_export", episodes=2, steps=10, image_size=32)
    assert rec["codebase_version"] == "v3.0" and rec["num_frames"] == 20 and "lerobot 0.6" in rec["reader"]
    for row in rec["frames"]:
        e, t = row["episode_index"], row["frame_index"]
        np.testing.assert_array_equal(np.float32(row["action"]), fake.episodes[e]["action"][t])
        np.testing.assert_array_equal(np.float32(row["observation.state"]), fake.episodes[e]["state"][t])
        assert row["task"] == fake.episodes[e]["instruction"]
        assert abs(row["observation.images.image"]["mean"][0] - fake.episodes[e]["codes"][t]) < 4.0


def test_overwrite_replaces_only_an_earlier_export(fake_sim, tmp_path):
    """--overwrite onto a user's folder is refused with its files intact; an earlier export of this
    module is replaced whole (issue 45)."""
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="LeRobot export"):
        export_lerobot.export(fake_sim.path, str(user), overwrite=True)
    assert (user / "notes.txt").read_text() == "keep me" and os.listdir(user) == ["notes.txt"]
    out = str(tmp_path / "out")
    export_lerobot.export(fake_sim.path, out)
    stray = os.path.join(out, "stale.txt")
    open(stray, "w").close()
    export_lerobot.export(fake_sim.path, out, overwrite=True)
    assert not os.path.exists(stray) and os.path.isfile(os.path.join(out, "meta", "info.json"))
