"""Our LeRobotDataset reader (evla_jax.data.lerobot) against datasets written by LeRobot itself.

The fixtures under tests/data/fixtures/lerobot/ were written by lerobot 0.6.1 (v3.0) and lerobot
0.3.3 (v2.1) with scripts/make_lerobot_fixtures.sh, which also recorded what LeRobot's own
LeRobotDataset(video_backend="pyav") returned for every frame (<fixture>.record.json). Each frame
is one flat colour (COLOUR below, as the script wrote it), so a wrong or shifted frame shows in
the mean however lossy the codec. Numeric columns must match exactly.
"""

import json
import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evla_jax.data.lerobot import LeRobotSource, lerobot_spec
from evla_jax.data.mixture import Mixture, make_lerobot_dataset
from evla_jax.data.statistics import statistics_of

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures", "lerobot")
VERSIONS = [v for v in ("v30", "v21") if os.path.isdir(os.path.join(HERE, v))]
CAMS = ("observation.images.front", "observation.images.wrist")
TASKS = ("pick up the red cube", "put the cube in the box")


def colour(camera, episode, frame):  # what scripts/lerobot_fixture_writer.py wrote
    return np.array([40 + 15 * frame, 60 + 100 * episode, 200 - 120 * camera], np.float64)


def numeric(episode, frame):
    t = float(frame)
    state = [100 * episode + t, 0.5 * t, -t, np.sin(t), np.cos(t), 0.25 * episode, 10 * t]
    action = [100 * episode + t + 1, 0.5 * t + 0.1, -t - 0.2, np.sin(t + 1), np.cos(t + 1),
              0.25 * episode + 0.01, 10 * t + 5]
    return np.float32(state), np.float32(action)


def record(version):
    with open(os.path.join(HERE, f"{version}.record.json")) as f:
        return json.load(f)


def rows_of(src):
    out = []
    for e in range(src.num_episodes):
        d = src.load(e)
        out += [{k: v[t] for k, v in d.items()} for t in range(len(d["timestamp"]))]
    return out


@pytest.fixture(params=VERSIONS)
def version(request):
    return request.param


def test_fixtures_present():
    assert VERSIONS == ["v30", "v21"], f"fixtures missing under {HERE}: run scripts/make_lerobot_fixtures.sh"


def test_every_frame_matches_lerobots_reader(version):
    rec = record(version)
    src = LeRobotSource(os.path.join(HERE, version), wrist=True)
    assert src.version == rec["codebase_version"] and src.tolerance_s == rec["tolerance_s"] == 1e-4
    rows = rows_of(src)
    assert len(rows) == rec["num_frames"] == 20
    for ours, theirs in zip(rows, rec["frames"]):
        e, t = theirs["episode_index"], theirs["frame_index"]
        for key in ("action", "observation.state"):  # exact, and the values that were written
            np.testing.assert_array_equal(ours[key], np.float32(theirs[key]))
        np.testing.assert_array_equal(ours["observation.state"], numeric(e, t)[0])
        np.testing.assert_array_equal(ours["action"], numeric(e, t)[1])
        assert np.float32(ours["timestamp"]) == np.float32(theirs["timestamp"])
        assert (int(ours["frame_index"]), ours["task"]) == (t, theirs["task"]) and ours["task"] == TASKS[e]
        for c, cam in enumerate(CAMS):
            mean = ours[cam].reshape(-1, 3).astype(np.float64).mean(0)
            np.testing.assert_allclose(mean, theirs[cam]["mean"], atol=0.5)  # same decoder: same pixels
            np.testing.assert_allclose(mean, colour(c, e, t), atol=4.0)  # codec loss only
            assert ours[cam].shape == (32, 32, 3) and theirs[cam]["shape"] == [3, 32, 32]


def test_statistics_match_lerobots_stats_json(version):
    src = LeRobotSource(os.path.join(HERE, version))
    st = statistics_of(src, progress=False)
    if version == "v30":
        with open(os.path.join(HERE, version, "meta", "stats.json")) as f:
            theirs = json.load(f)
    else:  # v2.1 keeps per-episode stats (meta/episodes_stats.jsonl): pool them
        with open(os.path.join(HERE, version, "meta", "episodes_stats.jsonl")) as f:
            eps = [json.loads(line)["stats"] for line in f if line.strip()]
        theirs = {}
        for key in ("action", "observation.state"):
            n = np.array([e[key]["count"][0] for e in eps], np.float64)[:, None]
            mean = np.array([e[key]["mean"] for e in eps])
            var = np.array([e[key]["std"] for e in eps]) ** 2
            pooled = (n * mean).sum(0) / n.sum()
            theirs[key] = {"mean": pooled, "min": np.min([e[key]["min"] for e in eps], 0),
                           "max": np.max([e[key]["max"] for e in eps], 0),
                           "std": np.sqrt((n * (var + (mean - pooled) ** 2)).sum(0) / n.sum())}
    for key in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(getattr(st.action, key), theirs["action"][key], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(st.proprio.mean[:7], theirs["observation.state"]["mean"], rtol=1e-5, atol=1e-5)
    assert st.num_transitions == 20 and st.num_trajectories == 2


def test_loader_batches_and_resume(version):
    root = os.path.join(HERE, version)
    kw = dict(batch_size=4, chunk=3, seed=3, image_size=None, shuffle_buffer=8, wrist=True, prefetch=0)
    it = make_lerobot_dataset(root, **kw)
    seen = set()
    batches = [next(it) for _ in range(6)]
    for b in batches:
        for i in range(4):
            e, t = int(b["episode_id"][i]), int(b["step"][i])
            seen.add((e, t))
            for k in range(3):  # chunks: future actions, the last one repeated past the end
                np.testing.assert_array_equal(b["actions"][i, k], numeric(e, min(t + k, 9))[1])
                assert b["pad_mask"][i, k] == (t + k <= 9)
            np.testing.assert_array_equal(b["proprio"][i], np.r_[numeric(e, t)[0], 0.0])
            assert b["instruction"][i] == TASKS[e]
            np.testing.assert_allclose(b["image"][i].reshape(-1, 3).mean(0), colour(0, e, t), atol=4.0)
            np.testing.assert_allclose(b["wrist_image"][i].reshape(-1, 3).mean(0), colour(1, e, t), atol=4.0)
    assert len(seen) == 20  # 24 draws over 20 frames: one epoch covers every frame once
    state = None
    it2 = make_lerobot_dataset(root, **kw)
    for _ in range(2):
        next(it2)
        state = it2.state()
    it3 = make_lerobot_dataset(root, resume_from=json.loads(json.dumps(state)), **kw)
    for want in batches[2:]:
        got = next(it3)
        for key in ("episode_id", "step", "actions", "image", "wrist_image"):
            np.testing.assert_array_equal(got[key], want[key])


def test_resize_to_model_size():
    it = make_lerobot_dataset(os.path.join(HERE, "v30"), batch_size=2, chunk=2, image_size=16, prefetch=0)
    b = next(it)
    assert b["image"].shape == (2, 16, 16, 3)
    for i in range(2):  # a flat frame stays flat through the resize
        np.testing.assert_allclose(b["image"][i].reshape(-1, 3).mean(0),
                                   colour(0, int(b["episode_id"][i]), int(b["step"][i])), atol=4.0)


def test_spec_inference_and_declared():
    src = LeRobotSource(os.path.join(HERE, "v30"))
    s = src.spec
    assert (s.image_key, s.wrist_key, s.state_key, s.action_key) == (CAMS[0], CAMS[1], "observation.state", "action")
    assert s.name == "lerobot_v30" and s.action_dim == 7 and s.action_mode == "absolute"
    s2 = lerobot_spec(src.features, dict(image=CAMS[1], wrist=None, action_mode="delta", name="x"))
    assert (s2.image_key, s2.wrist_key, s2.action_mode, s2.name) == (CAMS[1], None, "delta", "x")


# --- bad input ---------------------------------------------------------------------------------
@pytest.fixture
def copy(tmp_path):
    def make(version="v30"):
        dst = str(tmp_path / version)
        shutil.copytree(os.path.join(HERE, version), dst)
        return dst
    return make


def test_missing_video(copy, version):
    root = copy(version)
    vids = sorted(os.path.join(d, f) for d, _, fs in os.walk(os.path.join(root, "videos")) for f in fs
                  if "front" in d)
    os.remove(vids[-1])  # v3.0: the one shared file (episodes 0 and 1); v2.1: episode 1's
    first = 1 if version == "v21" else 0
    with pytest.raises(FileNotFoundError, match=rf"episode {first}'s video of observation.images.front is missing"):
        LeRobotSource(root)  # said when the source opens, before statistics or training


def test_unknown_codebase_version(copy):
    root = copy()
    path = os.path.join(root, "meta", "info.json")
    with open(path) as f:
        info = json.load(f)
    info["codebase_version"] = "v2.0"
    with open(path, "w") as f:
        json.dump(info, f)
    with pytest.raises(ValueError, match=r"codebase_version 'v2.0' is not one this reader knows"):
        LeRobotSource(root)


def test_spec_naming_missing_column():
    with pytest.raises(KeyError, match=r"state='observation.joints' is not a column"):
        LeRobotSource(os.path.join(HERE, "v30"), dict(state="observation.joints"))
    with pytest.raises(KeyError, match=r"image='observation.images.top' is not a column"):
        make_lerobot_dataset(os.path.join(HERE, "v30"), dict(image="observation.images.top"), batch_size=2)


def _rewrite(path, column, fn):
    t = pq.read_table(path)
    i = t.column_names.index(column)
    pq.write_table(t.set_column(i, column, pa.array(fn(t.column(column).to_numpy()), t.schema.field(column).type)),
                   path)


def test_timestamp_gap(copy, version):
    root = copy(version)
    data = sorted(os.path.join(d, f) for d, _, fs in os.walk(os.path.join(root, "data")) for f in fs)[-1]

    def shift(ts):  # episode 1, frames 5.. recorded 0.1 s late: a dropped frame
        ts = ts.copy()
        rows = np.arange(len(ts)) if version == "v21" else np.arange(10, 20)
        ts[rows[5:]] += np.float32(0.1)
        return ts

    _rewrite(data, "timestamp", shift)
    src = LeRobotSource(root)
    src.episode(0, chunk=2)  # the other episode is fine
    with pytest.raises(ValueError, match=r"episode 1 frame 5: timestamp 0.6000\d* s follows 0.4000\d* s"):
        statistics_of(src, progress=False)  # the statistics pass finds it before training starts


def test_frame_off_tolerance_and_missing_frame(copy):
    root = copy("v30")
    path = os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")
    _rewrite(path, "videos/observation.images.front/from_timestamp", lambda x: x + np.array([0.0, 0.03]))
    with pytest.raises(ValueError,
                       match=r"episode 1 frame 0: no observation.images.front frame within tolerance_s=0.0001"):
        LeRobotSource(root).episode(1, chunk=2)
    _rewrite(path, "videos/observation.images.front/from_timestamp", lambda x: np.array([0.0, 1.5]))
    with pytest.raises(ValueError, match=r"episode 1 frame 5: .*; the video ends at 1.900000 s"):
        LeRobotSource(root).episode(1, chunk=2)  # frames 5.. lie past the end of the video
    LeRobotSource(root).episode(0, chunk=2)


def test_mixture_names_and_errors():
    with pytest.raises(ValueError, match="data_dir is not set"):
        Mixture([("lerobot:" + os.path.join(HERE, "v30"), 1.0), ("evla_sim_x", 1.0)])
    with pytest.raises(ValueError, match="share a name"):
        Mixture([("lerobot:" + os.path.join(HERE, "v30"), 1.0), ("lerobot:" + os.path.join(HERE, "v30"), 1.0)])
    m = Mixture([("lerobot:" + os.path.join(HERE, "v30"), 2.0)], lerobot={"v30": dict(name="so101_pick")})
    assert m.names == [("so101_pick", 2.0)]
