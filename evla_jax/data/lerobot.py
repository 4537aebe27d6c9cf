"""Read a local LeRobotDataset (codebase v2.1 or v3.0) as a training source: pyarrow for the parquet
files, PyAV for the videos; no torch, no lerobot import.

Layouts (as LeRobot's writer lays them out; `meta/info.json` says which and holds the templates):
  both   meta/info.json (codebase_version, fps, features, data_path, video_path, chunks_size),
         meta/stats.json (LeRobot's statistics; ours are computed as for RLDS, statistics.py)
  v2.1   meta/episodes.jsonl, meta/tasks.jsonl; data/chunk-XXX/episode_XXXXXX.parquet and
         videos/chunk-XXX/<camera>/episode_XXXXXX.mp4, one file per episode, times from 0
  v3.0   meta/episodes/chunk-XXX/file-XXX.parquet (one row per episode: its data file, and per
         camera its video file and from_timestamp), meta/tasks.parquet; data and video files hold
         many episodes: a row's video frame is at from_timestamp + the row's timestamp
Which feature is which is a DatasetSpec whose keys are LeRobot's column names (`lerobot_spec`):
image_key the third-person camera, wrist_key the wrist camera, state_key / action_key the vectors,
action_mode delta or absolute. The reader serves loader.DataIterator as rlds.RLDSDataset and
memory.MemoryReader do, so chunks, statistics, mixture weights, the resumable order and the
transform are the RLDS path's own. Each episode's video segment is decoded once, when the sampler
loads the episode (the frames of a shuffle block are then held decoded: shuffle_buffer x H x W x 3
bytes), and a row's frame is the decoded frame nearest its timestamp. As LeRobot does, a frame
further than tolerance_s (LeRobot's default 1e-4 s) from its timestamp, or consecutive timestamps
not 1/fps apart (+- tolerance_s), is an error naming the episode and frame. This module writes
nothing (export_lerobot.py writes).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections import OrderedDict
from typing import Dict, List, Optional, Sequence

import numpy as np

from evla_jax.data.datasets import DatasetSpec
from evla_jax.data.trajectory import Episode, standardize

FORMAT = "evla_jax.data.lerobot/1"
VERSIONS = ("v2.1", "v3.0")
TOLERANCE_S = 1e-4  # lerobot's LeRobotDataset(tolerance_s=1e-4)
SPEC_FILE = "meta/evla_spec.json"  # our exporter's declared spec; LeRobot ignores the file
SPEC_FIELDS = ("name", "image", "wrist", "state", "action", "action_mode", "gripper_transform",
               "proprio_slices", "action_norm_mask")
PREFIX = "lerobot:"


def is_lerobot(entry: str) -> bool:
    return str(entry).startswith(PREFIX)


def default_name(root: str) -> str:
    base = os.path.basename(os.path.normpath(root)) or "dataset"
    return "lerobot_" + "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in base)


def _read_json(path: str, what: str):
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LeRobot dataset has no {what} {path!r}: is this a LeRobotDataset root "
                                f"(the folder holding meta/, data/, videos/)?")
    with open(path) as f:
        return json.load(f)


def _read_jsonl(path: str) -> List[dict]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LeRobot v2.1 dataset has no {path!r}; the dataset is incomplete")
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def lerobot_spec(features: dict, fields: Optional[dict] = None, name: str = "lerobot",
                 where: str = "") -> DatasetSpec:
    """The DatasetSpec of a LeRobot dataset with these info.json features. `fields` declares
    image / wrist (cameras), state / action (columns), action_mode, gripper_transform,
    proprio_slices, action_norm_mask, name; what is left out is inferred where unambiguous (the one
    camera without "wrist" in its name, the one with it, observation.state, action)."""
    fields = dict(fields or {})
    unknown = sorted(set(fields) - set(SPEC_FIELDS))
    if unknown:
        raise KeyError(f"LeRobot spec fields {unknown} are unknown; use {list(SPEC_FIELDS)}")
    cams = [k for k, v in features.items() if v.get("dtype") == "video"]
    listing = f"{where} has features {sorted(features)} (cameras {cams})"
    fix = ("declare it: config.data.lerobot = dict(image='observation.images.<camera>', "
           "wrist=..., state='observation.state', action='action', action_mode='absolute')")
    if "image" not in fields:
        third = [c for c in cams if "wrist" not in c.lower()]
        if len(third) != 1:
            raise ValueError(f"cannot tell which camera is the third-person image: {listing}; {fix}")
        fields["image"] = third[0]
    if "wrist" not in fields:
        wrists = [c for c in cams if "wrist" in c.lower()]
        fields["wrist"] = wrists[0] if len(wrists) == 1 else None
    fields.setdefault("state", "observation.state" if "observation.state" in features else None)
    fields.setdefault("action", "action")
    for role in ("image", "wrist", "state", "action"):
        col = fields[role]
        if col is None:
            continue
        if col not in features:
            raise KeyError(f"the spec's {role}={col!r} is not a column of the dataset: {listing}; "
                           f"name one of those")
        dtype = features[col].get("dtype")
        if role in ("image", "wrist") and dtype != "video":
            raise ValueError(f"the spec's {role}={col!r} is a {dtype!r} feature, not a video; this reader "
                             f"reads cameras stored as video (LeRobot's default, use_videos=True)")
        if role in ("state", "action") and (dtype in ("video", "image", "string") or
                                            len(features[col].get("shape", ())) != 1):
            raise ValueError(f"the spec's {role}={col!r} is {features[col]}, not a vector column")
    action_dim = int(features[fields["action"]]["shape"][0])
    kw = dict(name=fields.get("name") or name, image_key=fields["image"], wrist_key=fields["wrist"],
              state_key=fields["state"], action_key=fields["action"], language_key="task",
              action_mode=fields.get("action_mode", "absolute"),
              gripper_transform=fields.get("gripper_transform", "none"),
              proprio_slices=tuple(tuple(s) for s in fields.get("proprio_slices", ((0, None),))),
              action_dim=action_dim,
              action_norm_mask=tuple(bool(m) for m in fields.get("action_norm_mask", (True,) * action_dim)),
              description=f"LeRobotDataset {where}")
    return DatasetSpec(**kw)


def _vectors(table, column: str, n: int) -> np.ndarray:
    """A list / fixed-size-list column of pyarrow -> "N D" float32."""
    col = table.column(column).combine_chunks()
    flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32)
    return flat.reshape(n, -1) if n else flat.reshape(0, 0)


class LeRobotSource:
    """One local LeRobotDataset: metadata, checks, and episodes by index (loader.DataIterator's
    dataset interface: spec, num_episodes, dataset_hash, episode, numeric, image_shape, frames,
    close). `spec`: a DatasetSpec from lerobot_spec, or a dict of its fields, or None (the dataset's
    meta/evla_spec.json if our exporter wrote one, else inferred)."""

    def __init__(self, root: str, spec=None, wrist: bool = False, tolerance_s: float = TOLERANCE_S,
                 name: Optional[str] = None):
        import pyarrow.parquet as pq

        self._pq = pq
        self.root = self.path = os.path.abspath(os.fspath(root))
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"no LeRobot dataset folder {self.root!r}: pass the dataset root "
                                    f"(the folder holding meta/info.json)")
        self.info = _read_json(os.path.join(self.root, "meta", "info.json"), "meta/info.json")
        self.version = str(self.info.get("codebase_version"))
        if self.version not in VERSIONS:
            raise ValueError(f"{self.root}: codebase_version {self.version!r} is not one this reader knows "
                             f"({list(VERSIONS)}); convert it with LeRobot's converter "
                             f"(lerobot.datasets.v30.convert_dataset_v21_to_v30 for v2.1 -> v3.0)")
        self.fps = float(self.info["fps"])
        self.features = self.info["features"]
        self.tolerance_s, self.wrist = float(tolerance_s), bool(wrist)
        if spec is None and os.path.isfile(os.path.join(self.root, SPEC_FILE)):
            spec = _read_json(os.path.join(self.root, SPEC_FILE), SPEC_FILE)
        if not isinstance(spec, DatasetSpec):
            spec = lerobot_spec(self.features, spec, name or default_name(self.root), self.root)
        self.spec = spec
        if self.wrist and not spec.wrist_key:
            raise ValueError(f"a wrist image was asked for but the spec of {self.root} names no wrist "
                             f"camera (cameras: {self.cameras_all}); declare wrist=... or pass wrist=False")
        self.cameras = [spec.image_key] + ([spec.wrist_key] if self.wrist else [])
        self.episodes = self._episodes()
        self.num_episodes = len(self.episodes)
        self.tasks = self._tasks()
        self._files: "OrderedDict[str, dict]" = OrderedDict()
        self._lock = threading.Lock()  # the sampler reads the next block on a background thread
        self.dataset_hash = self._hash()

    @property
    def cameras_all(self) -> List[str]:
        return [k for k, v in self.features.items() if v.get("dtype") == "video"]

    # -- metadata -------------------------------------------------------------------------------
    def _episodes(self) -> List[dict]:
        if self.version == "v2.1":
            eps = _read_jsonl(os.path.join(self.root, "meta", "episodes.jsonl"))
            return sorted(({"episode_index": int(e["episode_index"]), "length": int(e["length"])}
                           for e in eps), key=lambda e: e["episode_index"])
        folder = os.path.join(self.root, "meta", "episodes")
        files = sorted(os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs if f.endswith(".parquet"))
        if not files:
            raise FileNotFoundError(f"LeRobot v3.0 dataset {self.root} has no meta/episodes/**/*.parquet")
        rows = []
        for path in files:
            cols = [c for c in self._pq.read_schema(path).names if not c.startswith("stats/")]
            rows += self._pq.read_table(path, columns=cols).to_pylist()  # not LeRobot's per-episode stats
        return sorted(rows, key=lambda e: int(e["episode_index"]))

    def _tasks(self) -> Dict[int, str]:
        if self.version == "v2.1":
            return {int(t["task_index"]): str(t["task"])
                    for t in _read_jsonl(os.path.join(self.root, "meta", "tasks.jsonl"))}
        path = os.path.join(self.root, "meta", "tasks.parquet")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"LeRobot v3.0 dataset {self.root} has no meta/tasks.parquet")
        table = self._pq.read_table(path)
        names = [c for c in table.column_names if c != "task_index"]  # the pandas index: the task
        text = table.column("task" if "task" in names else names[0]).to_pylist()
        return {int(i): str(t) for i, t in zip(table.column("task_index").to_pylist(), text)}

    def data_file(self, ep: dict) -> str:
        e = ep["episode_index"]
        if self.version == "v2.1":
            rel = self.info["data_path"].format(episode_chunk=e // int(self.info["chunks_size"]), episode_index=e)
        else:
            rel = self.info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        return os.path.join(self.root, rel)

    def video_file(self, ep: dict, camera: str):
        """(path, from_timestamp) of one episode's video segment of `camera`."""
        e = ep["episode_index"]
        if self.version == "v2.1":
            rel = self.info["video_path"].format(episode_chunk=e // int(self.info["chunks_size"]),
                                                 video_key=camera, episode_index=e)
            return os.path.join(self.root, rel), 0.0
        rel = self.info["video_path"].format(video_key=camera, chunk_index=ep[f"videos/{camera}/chunk_index"],
                                             file_index=ep[f"videos/{camera}/file_index"])
        return os.path.join(self.root, rel), float(ep[f"videos/{camera}/from_timestamp"])

    def _hash(self) -> str:
        h = hashlib.sha256(json.dumps([FORMAT, self.version, self.info, self.episodes, self.tasks],
                                      sort_keys=True, default=str).encode())
        for d in ("data", "videos"):
            for folder, _, files in sorted(os.walk(os.path.join(self.root, d))):
                for f in sorted(files):
                    p = os.path.join(folder, f)
                    h.update(f"{os.path.relpath(p, self.root)}:{os.path.getsize(p)}".encode())
        return h.hexdigest()

    # -- rows -----------------------------------------------------------------------------------
    def _file_rows(self, path: str) -> dict:
        """Every row of one data file (numeric columns only), cached for the next episodes."""
        with self._lock:
            if path in self._files:
                self._files.move_to_end(path)
                return self._files[path]
        if not os.path.isfile(path):
            raise FileNotFoundError(f"LeRobot dataset {self.root} lacks its data file {path!r}")
        vec = [c for c in (self.spec.action_key, self.spec.state_key) if c]
        cols = ["episode_index", "frame_index", "timestamp", "task_index"] + vec
        table = self._pq.read_table(path, columns=cols)
        n = table.num_rows
        rows = {c: table.column(c).to_numpy() for c in cols[:4]}
        rows.update({c: _vectors(table, c, n) for c in vec})
        with self._lock:
            self._files[path] = rows
            while len(self._files) > 4:
                self._files.popitem(last=False)
        return rows

    def rows(self, episode_id: int) -> dict:
        """One episode's rows in frame order: frame_index, timestamp, task_index, the spec's vector
        columns; checked against the episode's length and for 1/fps timestamps."""
        if not 0 <= episode_id < self.num_episodes:
            raise IndexError(f"episode {episode_id} of {self.num_episodes} in {self.root}")
        ep = self.episodes[episode_id]
        e = ep["episode_index"]
        rows = self._file_rows(self.data_file(ep))
        sel = np.flatnonzero(rows["episode_index"] == e)
        sel = sel[np.argsort(rows["frame_index"][sel], kind="stable")]
        out = {k: v[sel] for k, v in rows.items()}
        if len(sel) != int(ep["length"]):
            raise ValueError(f"{self.root}: episode {e} has {len(sel)} rows in {self.data_file(ep)} but its "
                             f"metadata says length {ep['length']}: the dataset is incomplete")
        ts = out["timestamp"].astype(np.float64)
        gap = np.flatnonzero(np.abs(np.diff(ts) - 1.0 / self.fps) > self.tolerance_s)
        if gap.size:
            i = int(gap[0]) + 1
            raise ValueError(f"{self.root}: episode {e} frame {int(out['frame_index'][i])}: timestamp "
                             f"{ts[i]:.6f} s follows {ts[i - 1]:.6f} s, not 1/fps = {1 / self.fps:.6f} s later "
                             f"(+- tolerance_s {self.tolerance_s:g}): a gap or a duplicate in the recording. "
                             f"Drop or re-record the episode (LeRobot's reader refuses it too).")
        unknown = sorted(set(out["task_index"].tolist()) - set(self.tasks))
        if unknown:
            raise KeyError(f"{self.root}: episode {e} names task_index {unknown}, not in the tasks file")
        return out

    def video(self, episode_id: int, camera: str, timestamps: np.ndarray) -> np.ndarray:
        """The frames of `camera` at one episode's row timestamps: "T H W 3" uint8."""
        ep = self.episodes[episode_id]
        e = ep["episode_index"]
        path, start = self.video_file(ep, camera)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{self.root}: episode {e}'s video of {camera} is missing ({path}); "
                                    f"re-download or re-encode the dataset's videos")
        query = start + np.asarray(timestamps, np.float64)
        times, frames, ended = decode_segment(path, float(query.min()), float(query.max()))
        if not frames:
            raise ValueError(f"{self.root}: episode {e} frame 0: no frame of {camera} decodes from {path} "
                             f"at {query.min():.4f}..{query.max():.4f} s")
        times = np.asarray(times)
        near = np.abs(query[:, None] - times[None, :]).argmin(1)
        off = np.abs(times[near] - query)
        bad = np.flatnonzero(off >= self.tolerance_s)
        if bad.size:
            i = int(bad[0])
            where = (f"the video ends at {times.max():.6f} s" if ended and query[i] > times.max()
                     else f"nearest frame at {times[near[i]]:.6f} s")
            raise ValueError(f"{self.root}: episode {e} frame {i}: no {camera} frame within tolerance_s="
                             f"{self.tolerance_s:g} s of its timestamp ({query[i] - start:.6f} s, {query[i]:.6f} s "
                             f"in {os.path.basename(path)}; {where}): a missing or shifted frame. Re-encode "
                             f"the episode's video, or fix its timestamps / from_timestamp in meta/episodes")
        out = np.stack([frames[j] for j in near])
        want = self.image_shape(camera == self.spec.wrist_key and camera != self.spec.image_key)
        if out.shape[1:] != want:
            raise ValueError(f"{self.root}: episode {e}: {camera} decodes as {out.shape[1:]}, info.json says {want}")
        return out

    def load(self, episode_id: int, decode: bool = True) -> dict:
        """One episode as arrays: the rows (see rows()), "task" (list of str) and, with decode, each
        of the spec's cameras as "T H W 3" uint8."""
        out = self.rows(episode_id)
        out["task"] = [self.tasks[int(i)] for i in out["task_index"]]
        if decode:
            for cam in self.cameras:
                out[cam] = self.video(episode_id, cam, out["timestamp"])
        return out

    # -- loader interface -----------------------------------------------------------------------
    def _raw(self, d: dict) -> dict:
        s = self.spec
        raw = {f"steps/{s.action_key}": d[s.action_key],
               f"steps/{s.language_key}": [t.encode("utf-8") for t in d["task"]]}
        if s.state_key:
            raw[f"steps/observation/{s.state_key}"] = d[s.state_key]
        for cam in self.cameras:
            if cam in d:
                raw[f"steps/observation/{cam}"] = list(d[cam])
        return raw

    def episode(self, episode_id: int, chunk: int) -> Episode:
        return standardize(self.spec, self._raw(self.load(episode_id)), chunk, episode_id, self.wrist)

    def numeric(self, episode_id: int) -> dict:
        raw = self._raw(self.load(episode_id, decode=False))
        return {k: v for k, v in raw.items() if k != f"steps/{self.spec.language_key}"}

    def image_shape(self, wrist: bool = False) -> tuple:
        key = self.spec.wrist_key if wrist else self.spec.image_key
        f = self.features[key]
        names, shape = list(f.get("names") or []), [int(x) for x in f["shape"]]
        if names[:1] in (["channels"], ["channel"]) or (len(shape) == 3 and shape[0] == 3 and shape[2] != 3):
            shape = shape[1:] + shape[:1]  # stored "C H W"; frames decode as "H W C"
        return tuple(shape)

    def frames(self, images: Sequence[np.ndarray], size: Optional[int]) -> np.ndarray:
        """Decoded frames -> "N S S 3" uint8; resized as the loader resizes (augment.resize_like_loader)
        only when `size` differs from the stored size."""
        x = np.stack(images)
        if size is None or x.shape[1:3] == (size, size):
            return x
        from evla_jax.data import augment

        return np.asarray(augment.resize_like_loader(x, int(size)))

    def close(self) -> None:
        with self._lock:
            self._files.clear()


def decode_segment(path: str, first_s: float, last_s: float):
    """PyAV: seek to the keyframe at or before first_s, decode until a frame at or after last_s.
    Returns (times in seconds, "H W 3" uint8 frames) of every decoded frame, and whether decoding
    ran to the end of the video before reaching last_s."""
    import av

    times, frames, ended = [], [], True
    with av.open(path) as container:
        stream = container.streams.video[0]
        container.seek(max(0, int(round(first_s / stream.time_base)) - 1), backward=True, any_frame=False,
                       stream=stream)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * stream.time_base)
            times.append(t)
            frames.append(frame.to_ndarray(format="rgb24"))
            if t >= last_s:
                ended = False
                break
    return times, frames, ended


def spec_fields(spec: DatasetSpec) -> dict:
    """A DatasetSpec made by lerobot_spec -> the declared fields (for meta/evla_spec.json)."""
    return dict(name=spec.name, image=spec.image_key, wrist=spec.wrist_key, state=spec.state_key,
                action=spec.action_key, action_mode=spec.action_mode, gripper_transform=spec.gripper_transform,
                proprio_slices=[list(s) for s in spec.proprio_slices],
                action_norm_mask=list(spec.action_norm_mask))


__all__ = ["LeRobotSource", "lerobot_spec", "decode_segment", "is_lerobot", "default_name", "spec_fields"]
