"""The LeRobot reader on datasets as users have them (issue 45): cameras stored as `image`
features (PNG bytes in the parquet rows, LeRobot's use_videos=False) read as well as video ones,
rows in any order within a data file served in frame order, and a truncated info.json, data
parquet, episodes parquet or mp4 refused in one error naming the file when the source opens,
before statistics or training. train.py on such a dataset (the README's LeRobot route, a list
override) exits 1 with one line naming the file and writes nothing."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evla_jax.data.lerobot import LeRobotSource

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
HERE = os.path.join(ROOT, "tests", "data", "fixtures", "lerobot")
CAMS = ("observation.images.front", "observation.images.wrist")
SPEC = dict(image=CAMS[0], wrist=CAMS[1])


def files_under(folder) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def copy(tmp_path, version="v30"):
    dst = str(tmp_path / version)
    shutil.copytree(os.path.join(HERE, version), dst)
    return dst


def data_files(root):
    return sorted(os.path.join(d, f) for d, _, fs in os.walk(os.path.join(root, "data")) for f in fs)


def to_image_features(root):
    """Rewrite a video dataset as LeRobot writes one with use_videos=False: each camera a column
    of {bytes: PNG, path: None} structs in the data parquet, dtype "image" in info.json, no videos.
    The PNGs hold the frames the video reader decodes, so both readers must agree exactly."""
    from PIL import Image

    src = LeRobotSource(root, dict(SPEC), wrist=True)
    frames = {cam: {} for cam in CAMS}
    for e in range(src.num_episodes):
        d = src.load(e)
        ep = src.episodes[e]["episode_index"]
        for cam in CAMS:
            for fi, img in zip(d["frame_index"].tolist(), d[cam]):
                frames[cam][(ep, fi)] = img
    kind = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    for path in data_files(root):
        t = pq.read_table(path)
        keys = list(zip(t.column("episode_index").to_pylist(), t.column("frame_index").to_pylist()))
        for cam in CAMS:
            cells = []
            for k in keys:
                buf = io.BytesIO()
                Image.fromarray(frames[cam][k]).save(buf, format="PNG")
                cells.append({"bytes": buf.getvalue(), "path": None})
            t = t.append_column(cam, pa.array(cells, kind))
        pq.write_table(t, path)
    info_path = os.path.join(root, "meta", "info.json")
    info = json.load(open(info_path))
    for cam in CAMS:
        info["features"][cam] = {"dtype": "image", "shape": info["features"][cam]["shape"],
                                 "names": ["height", "width", "channel"]}
    json.dump(info, open(info_path, "w"), indent=2)
    shutil.rmtree(os.path.join(root, "videos"))
    return frames


@pytest.mark.parametrize("version", ["v30", "v21"])
def test_image_features_read_as_the_video_ones(tmp_path, version):
    video = LeRobotSource(os.path.join(HERE, version), dict(SPEC), wrist=True)
    root = copy(tmp_path, version)
    to_image_features(root)
    images = LeRobotSource(root, dict(SPEC), wrist=True)
    assert images.cameras_all == list(CAMS) and not images.is_video(CAMS[0])
    for e in range(video.num_episodes):
        a, b = video.load(e), images.load(e)
        for cam in CAMS:
            assert b[cam].dtype == np.uint8 and b[cam].shape == a[cam].shape
            np.testing.assert_array_equal(b[cam], a[cam])
        ea, eb = video.episode(e, chunk=2), images.episode(e, chunk=2)
        np.testing.assert_array_equal(np.asarray(eb.images), np.asarray(ea.images))
    assert LeRobotSource(root).spec.image_key == CAMS[0]  # inferred among image features too


def test_rows_stored_out_of_order_are_served_in_frame_order(tmp_path):
    """Bug guarded: data/lerobot.py not sorting an episode's rows by frame_index."""
    ref = LeRobotSource(os.path.join(HERE, "v30"))
    root = copy(tmp_path)
    path = data_files(root)[0]
    t = pq.read_table(path)
    order = np.random.default_rng(0).permutation(t.num_rows)
    assert not np.all(np.diff(order) > 0)
    pq.write_table(t.take(pa.array(order)), path)
    src = LeRobotSource(root)
    for e in range(ref.num_episodes):
        a, b = ref.rows(e), src.rows(e)
        assert np.all(np.diff(b["frame_index"]) == 1)
        for k in a:
            np.testing.assert_array_equal(b[k], a[k])
        np.testing.assert_array_equal(np.asarray(src.episode(e, chunk=2).actions),
                                      np.asarray(ref.episode(e, chunk=2).actions))


def _truncate(path, keep=0.5):
    data = open(path, "rb").read()
    open(path, "wb").write(data[:int(len(data) * keep)])


def _victim(root, which):
    if which == "info.json":
        return os.path.join(root, "meta", "info.json")
    if which == "data parquet":
        return data_files(root)[0]
    if which == "episodes parquet":
        return os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")
    return os.path.join(root, "videos", CAMS[0], "chunk-000", "file-000.mp4")


@pytest.mark.parametrize("which", ["info.json", "data parquet", "episodes parquet", "mp4"])
@pytest.mark.parametrize("keep", [0.5, 0.9])
def test_a_truncated_file_is_named_when_the_source_opens(tmp_path, which, keep):
    root = copy(tmp_path)
    victim = _victim(root, which)
    _truncate(victim, keep)
    with pytest.raises((ValueError, KeyError)) as e:
        LeRobotSource(root, dict(SPEC))
    msg = str(e.value)
    assert victim in msg and "\n" not in msg and len(msg) < 600, msg
    assert "re-download" in msg


@pytest.mark.parametrize("which", ["mp4", "info.json", "data parquet"])
def test_train_py_on_a_truncated_file_is_one_line_and_writes_nothing(tmp_path, which):
    root = copy(tmp_path)
    victim = _victim(root, which)
    _truncate(victim, 0.9)  # an mp4 cut so: PyAV opens it (its moov box comes first), its frames are gone
    wd = tmp_path / "run"
    before = files_under(tmp_path)
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.pop("EVLA_DEBUG", None)
    p = subprocess.run([sys.executable, "train.py", "--config=configs/so101.py:debug",
                        f"--config.data.datasets=[('lerobot:{root}', 1.0)]", f"--config.workdir={wd}"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stdout[-2000:] + p.stderr[-2000:]
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train.py: error:"), p.stderr[-3000:]
    assert victim in lines[0] and "truncated" in lines[0]
    assert files_under(tmp_path) == before and not wd.exists()  # no statistics, no checkpoints/
