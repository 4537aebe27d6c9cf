"""Write our RLDS datasets (evla_sim_*, evla_arm_*, any LIBERO-layout one) as LeRobotDatasets, codebase
v3.0 layout, so that LeRobot users can train on them:

  python -m evla_jax.data.export_lerobot --rlds=data/sim/evla_sim_real/1.0.0 --out=lerobot/evla_sim_real

Output (what lerobot 0.6's reader reads; scripts/make_lerobot_fixtures.sh checks it with LeRobot):
  meta/info.json, meta/stats.json, meta/tasks.parquet, meta/episodes/chunk-000/file-000.parquet,
  data/chunk-000/file-NNN.parquet, videos/<camera>/chunk-000/file-NNN.mp4 (episodes concatenated;
  AV1 by default, LeRobot's encoder settings: yuv420p, g=2, crf=30), and meta/evla_spec.json (which
  camera is which, the action mode and our gripper convention; LeRobot ignores it, lerobot.py reads
  it, so the export trains as the RLDS dataset does). Features: observation.images.image (and
  .wrist_image), observation.state, observation.joint_state, action, plus LeRobot's timestamp,
  frame_index, episode_index, index, task_index. Written into a hidden folder beside --out and
  renamed into place at the end: an interrupted export leaves nothing at --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import fractions
import json
import os
import shutil
import uuid
from typing import List, Optional

import numpy as np

from evla_jax.data.lerobot import SPEC_FILE, spec_fields

CODEBASE_VERSION = "v3.0"
VIDEO_OPTIONS = {"g": "2", "crf": "30", "preset": "12"}  # LeRobot's RGB encoder defaults
EPISODES_PER_FILE = 500  # data and video files hold this many episodes (LeRobot caps files by size)


def open_rlds(path: str, name: Optional[str] = None):
    """An RLDS dataset folder (<data_dir>/<name>/<version>, or <data_dir>/<name>) -> RLDSDataset."""
    from evla_jax.data.datasets import get_spec
    from evla_jax.data.rlds import RLDSDataset

    path = os.path.abspath(path)
    if os.path.isfile(os.path.join(path, "dataset_info.json")):
        version, name_dir = os.path.basename(path), os.path.dirname(path)
    else:
        version, name_dir = None, path
    spec = get_spec(name or os.path.basename(name_dir))
    if version:
        spec = dataclasses.replace(spec, version=version)
    ds = RLDSDataset(spec, os.path.dirname(name_dir))
    obs = ds.builder.info.features["steps"]["observation"]
    features = {k: tuple(obs[k].shape) for k in obs.keys()}
    has_wrist = bool(spec.wrist_key) and spec.wrist_key in features
    if has_wrist:
        ds = RLDSDataset(spec, os.path.dirname(name_dir), wrist=True)
    if "joint_state" in features:  # not read by training, kept in the export
        ds._layout["steps/observation/joint_state"] = ("float", features["joint_state"])
    return ds, features, has_wrist


def _encoder(path: str, fps: int, size, vcodec: str):
    import av

    container = av.open(path, mode="w", format="mp4")
    stream = container.add_stream(vcodec, rate=fps, options=dict(VIDEO_OPTIONS) if "av1" in vcodec else {})
    stream.height, stream.width = int(size[0]), int(size[1])
    stream.pix_fmt = "yuv420p"
    stream.codec_context.time_base = fractions.Fraction(1, fps)
    return container, stream


def _encode(container, stream, images, start: int) -> None:
    import av

    for i, img in enumerate(images):
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        frame.pts = start + i
        for packet in stream.encode(frame):
            container.mux(packet)


def _close(container, stream) -> None:
    for packet in stream.encode():
        container.mux(packet)
    container.close()


def _hf_features(vectors: dict) -> dict:
    """The `huggingface` schema metadata LeRobot's datasets-based reader casts the rows with."""
    feats = {k: {"feature": {"dtype": "float32", "_type": "Value"}, "length": int(d), "_type": "List"}
             for k, d in vectors.items()}
    feats["timestamp"] = {"dtype": "float32", "_type": "Value"}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "_type": "Value"}
    return {"info": {"features": feats}}


def _write_table(columns: dict, path: str, metadata: Optional[dict] = None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(columns)
    if metadata:
        table = table.replace_schema_metadata({k: json.dumps(v) for k, v in metadata.items()})
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pq.write_table(table, path)


def _vec_column(x: np.ndarray):
    import pyarrow as pa

    x = np.ascontiguousarray(x, np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), int(x.shape[1]))


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    q = lambda p: np.quantile(x, p, axis=0).tolist()  # noqa: E731
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "count": [int(x.shape[0])], "q01": q(0.01), "q10": q(0.1),
            "q50": q(0.5), "q90": q(0.9), "q99": q(0.99)}


def _ours(folder: str) -> bool:
    """A LeRobot export this module wrote: its marker, or (exports from before the marker) its spec file."""
    from evla_jax import atomic

    return atomic.has_marker(folder) or os.path.isfile(os.path.join(folder, SPEC_FILE))


def export(rlds: str, out: str, name: Optional[str] = None, fps: int = 10, vcodec: str = "libsvtav1",
           overwrite: bool = False, robot_type: str = "evla_arm") -> str:
    """Write the RLDS dataset at `rlds` as a LeRobotDataset at `out` (atomically); returns `out`."""
    from evla_jax import atomic

    out = os.path.abspath(out)
    # --overwrite replaces only a LeRobot export this module wrote (its marker), never a user's folder
    atomic.check_replace(out, overwrite, _ours, what="LeRobot export")
    ds, obs_features, has_wrist = open_rlds(rlds, name)
    spec = ds.spec
    cams = {"observation.images.image": "image"}
    if has_wrist:
        cams["observation.images.wrist_image"] = "wrist_image"
    vectors = {"observation.state": "steps/observation/state", "action": "steps/action"}
    if "joint_state" in obs_features:
        vectors["observation.joint_state"] = "steps/observation/joint_state"
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    tmp = os.path.join(parent, f".{os.path.basename(out)}.tmp-{uuid.uuid4().hex[:8]}")
    os.makedirs(os.path.join(tmp, "meta"))
    try:
        _write(ds, tmp, spec, cams, vectors, fps, vcodec, robot_type)
        atomic.write_marker(tmp, __name__)
        atomic.swap_in(tmp, out, _ours, what="LeRobot export")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        ds.close()
    return out


def _write(ds, root, spec, cams, vectors, fps, vcodec, robot_type) -> None:
    n_eps = ds.num_episodes
    if n_eps == 0:
        raise ValueError(f"{ds.path} holds no episodes: nothing to export")
    tasks: dict = {}
    episodes: List[dict] = []
    all_vec = {k: [] for k in vectors}
    pix_sum = {c: [] for c in cams}
    shapes = {}
    index = 0
    writers = {}
    for e in range(n_eps):
        f = e // EPISODES_PER_FILE
        if e % EPISODES_PER_FILE == 0:
            for c, (cont, st) in writers.items():
                _close(cont, st)
            writers, cols, file_start = {}, {k: [] for k in list(vectors) + ["timestamp", "frame_index",
                                                                         "episode_index", "index",
                                                                         "task_index"]}, index
        raw = ds.parse(ds.read_raw(e))
        t_len = len(raw["steps/action"])
        text = raw["steps/language_instruction"][0]
        text = text.decode("utf-8") if isinstance(text, bytes) else str(text)
        task = tasks.setdefault(text, len(tasks))
        ep = {"episode_index": e, "tasks": [text], "length": t_len, "data/chunk_index": 0, "data/file_index": f,
              "dataset_from_index": index, "dataset_to_index": index + t_len}
        for cam, key in cams.items():
            images = ds.frames(raw[f"steps/observation/{key}"], None)
            shapes[cam] = images.shape[1:]
            if cam not in writers:
                path = os.path.join(root, "videos", cam, "chunk-000", f"file-{f:03d}.mp4")
                os.makedirs(os.path.dirname(path), exist_ok=True)
                writers[cam] = _encoder(path, fps, images.shape[1:3], vcodec)
            _encode(*writers[cam], images, index - file_start)
            pix_sum[cam].append(images.reshape(-1, 3)[:: max(1, images.shape[1] * images.shape[2] // 64)] / 255.0)
            ep.update({f"videos/{cam}/chunk_index": 0, f"videos/{cam}/file_index": f,
                       f"videos/{cam}/from_timestamp": (index - file_start) / fps,
                       f"videos/{cam}/to_timestamp": (index - file_start + t_len) / fps})
        for k, key in vectors.items():
            v = np.asarray(raw[key], np.float32).reshape(t_len, -1)
            cols[k].append(v)
            all_vec[k].append(v)
        cols["timestamp"].append((np.arange(t_len) / fps).astype(np.float32))
        cols["frame_index"].append(np.arange(t_len, dtype=np.int64))
        cols["episode_index"].append(np.full(t_len, e, np.int64))
        cols["index"].append(np.arange(index, index + t_len, dtype=np.int64))
        cols["task_index"].append(np.full(t_len, task, np.int64))
        ep.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        episodes.append(ep)
        index += t_len
        if e % EPISODES_PER_FILE == EPISODES_PER_FILE - 1 or e == n_eps - 1:
            data = {k: (_vec_column(np.concatenate(v)) if k in vectors else np.concatenate(v))
                    for k, v in cols.items()}
            _write_table(data, os.path.join(root, "data", "chunk-000", f"file-{f:03d}.parquet"),
                         {"huggingface": _hf_features({k: all_vec[k][0].shape[1] for k in vectors})})
    for cont, st in writers.values():
        _close(cont, st)
    _write_meta(root, spec, cams, vectors, shapes, all_vec, pix_sum, tasks, episodes, index, fps, vcodec,
                robot_type)


def _write_meta(root, spec, cams, vectors, shapes, all_vec, pix_sum, tasks, episodes, total, fps, vcodec,
                robot_type) -> None:
    import pyarrow as pa

    codec = "av1" if "av1" in vcodec else vcodec.replace("lib", "").replace("x264", "h264")
    features = {}
    for cam in cams:
        h, w, c = (int(x) for x in shapes[cam])
        features[cam] = {"dtype": "video", "shape": [h, w, c], "names": ["height", "width", "channels"],
                         "info": {"video.height": h, "video.width": w, "video.codec": codec,
                                  "video.pix_fmt": "yuv420p", "video.fps": fps, "video.channels": c,
                                  "has_audio": False, "video.g": 2, "video.crf": 30, "is_depth_map": False}}
    for k in vectors:
        features[k] = {"dtype": "float32", "shape": [int(all_vec[k][0].shape[1])], "names": None}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                  ("index", "int64"), ("task_index", "int64")):
        features[k] = {"dtype": dt, "shape": [1], "names": None}
    info = {"codebase_version": CODEBASE_VERSION, "fps": fps, "features": features,
            "total_episodes": len(episodes), "total_frames": int(total), "total_tasks": len(tasks),
            "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "robot_type": robot_type, "splits": {"train": f"0:{len(episodes)}"}}
    stats = {k: _stats(np.concatenate(v)) for k, v in all_vec.items()}
    for cam, parts in pix_sum.items():
        s = _stats(np.concatenate(parts))
        stats[cam] = {k: (v if k == "count" else [[[x]] for x in v]) for k, v in s.items()}
    ts = np.concatenate([np.arange(e["length"]) / fps for e in episodes])
    stats["timestamp"] = _stats(ts[:, None])
    fields = spec_fields(spec)
    fields.update(image="observation.images.image", wrist="observation.images.wrist_image" if
                  "observation.images.wrist_image" in cams else None, state="observation.state", action="action")
    for rel, obj in (("meta/info.json", info), ("meta/stats.json", stats), (SPEC_FILE, fields)):
        with open(os.path.join(root, rel), "w") as f:
            json.dump(obj, f, indent=4)
    names = sorted(tasks, key=tasks.get)
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
         "metadata": None}], "attributes": {}, "pandas_version": "2.3.3"}
    _write_table({"task_index": pa.array([tasks[t] for t in names], pa.int64()), "task": pa.array(names)},
                 os.path.join(root, "meta", "tasks.parquet"), {"pandas": pandas_meta})
    cols = {k: [ep[k] for ep in episodes] for k in episodes[0]}
    cols["tasks"] = pa.array(cols["tasks"], pa.list_(pa.string()))
    _write_table(cols, os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rlds", required=True, help="the RLDS dataset: <data_dir>/<name>/<version> or <data_dir>/<name>")
    p.add_argument("--out", required=True, help="the LeRobotDataset root to write")
    p.add_argument("--name", default=None, help="dataset name for its DatasetSpec (default: the folder's)")
    p.add_argument("--fps", type=int, default=10, help="recording rate (our sim and arm record at 10 Hz)")
    p.add_argument("--vcodec", default="libsvtav1", help="libsvtav1 (LeRobot's default) or libx264")
    p.add_argument("--robot_type", default="evla_arm")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    out = export(a.rlds, a.out, a.name, a.fps, a.vcodec, a.overwrite, a.robot_type)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
