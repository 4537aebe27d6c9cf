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
Cameras are features of dtype "video" (mp4 files) or "image" (PNG/JPEG bytes in the parquet rows,
HF datasets' Image layout {bytes, path}, as LeRobot writes with use_videos=False); both are read.
Every file the dataset names (info.json, the metadata, each data parquet's footer, each mp4's box
structure) is checked when the source opens, before statistics or training start: a truncated or
corrupt one is one error naming the file. Rows are served sorted by frame_index within an episode
(a data file need not hold them in order).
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


CAMERA_DTYPES = ("video", "image")
_FIX = "re-download or re-copy the dataset (the file is truncated or corrupt)"


def _read_json(path: str, what: str):
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LeRobot dataset has no {what} {path!r}: is this a LeRobotDataset root "
                                f"(the folder holding meta/, data/, videos/)?")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e}): {_FIX}") from None


def _read_jsonl(path: str) -> List[dict]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LeRobot v2.1 dataset has no {path!r}; the dataset is incomplete")
    out = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for i, line in enumerate(f, start=1):
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise ValueError(f"{path} line {i} is not valid JSON ({e}): {_FIX}") from None
    return out


def _short(e: BaseException) -> str:
    text = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), "")
    return f"{type(e).__name__}: {text[:160]}"


def _read_parquet(pq, path: str, columns=None, what: str = "parquet file"):
    """pyarrow's read_table, with a truncated or corrupt file said in one line naming it."""
    try:
        return pq.read_table(path, columns=columns)
    except (OSError, ValueError) as e:  # pyarrow.ArrowInvalid is a ValueError, ArrowIOError an OSError
        raise ValueError(f"{path}: the {what} does not read ({_short(e)}): {_FIX}") from None


_CHECKED: set = set()  # (path, size, mtime_ns) of files already checked by this process


def _file_key(path: str) -> tuple:
    st = os.stat(path)
    return (os.path.abspath(path), st.st_size, st.st_mtime_ns)


def check_parquet(pq, path: str, columns: Sequence[str]) -> None:
    """The file's footer reads and it has `columns`; ValueError naming the file otherwise."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LeRobot data file {path!r} is missing: {_FIX}")
    key = _file_key(path)
    if key in _CHECKED:
        return
    try:
        names = pq.read_schema(path).names
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: the parquet file does not read ({_short(e)}): {_FIX}") from None
    missing = [c for c in columns if c not in names]
    if missing:
        raise KeyError(f"{path} lacks the columns {missing} (it has {names}): the dataset is incomplete or "
                       f"its meta/info.json describes another layout")
    _CHECKED.add(key)


def check_mp4(path: str) -> None:
    """Walk the top-level ISO-BMFF boxes (ftyp, moov, mdat, ...): each must fit in the file, and a
    moov box must be there. A truncated copy fails here, before any frame is decoded (PyAV would
    fail mid-training, or open it and decode nothing)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LeRobot video {path!r} is missing: re-download or re-encode the dataset's videos")
    key = _file_key(path)
    if key in _CHECKED:
        return
    size, pos, boxes = os.path.getsize(path), 0, []
    problem = None
    with open(path, "rb") as f:
        while pos < size:
            f.seek(pos)
            head = f.read(16)
            if len(head) < 8:
                problem = f"{size - pos} stray bytes at offset {pos}"
                break
            n, kind = int.from_bytes(head[:4], "big"), head[4:8]
            if n == 1:
                n = int.from_bytes(head[8:16], "big") if len(head) == 16 else 0
            elif n == 0:
                n = size - pos
            if n < 8 or pos + n > size:
                problem = f"box {kind!r} at offset {pos} declares {n} bytes, the file ends after {size - pos}"
                break
            boxes.append(kind)
            pos += n
    if problem is None and b"moov" not in boxes:
        problem = f"no moov box (boxes {[b.decode('latin-1') for b in boxes]})"
    if problem is not None:
        raise ValueError(f"{path}: truncated or corrupt mp4 ({problem}): re-download or re-encode the video")
    _CHECKED.add(key)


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
    cams = [k for k, v in features.items() if v.get("dtype") in CAMERA_DTYPES]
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
        if role in ("image", "wrist") and dtype not in CAMERA_DTYPES:
            raise ValueError(f"the spec's {role}={col!r} is a {dtype!r} feature, not a camera; this reader "
                             f"reads cameras stored as video or image features")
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
        self.check_files()
        self.dataset_hash = self._hash()

    @property
    def cameras_all(self) -> List[str]:
        return [k for k, v in self.features.items() if v.get("dtype") in CAMERA_DTYPES]

    def is_video(self, camera: str) -> bool:
        return self.features[camera].get("dtype") == "video"

    def check_files(self) -> None:
        """Every data file and every video of the spec's cameras is there and whole (see the module
        docstring); cheap: parquet footers and mp4 box headers, no frame decoded."""
        cols = ["episode_index", "frame_index", "timestamp", "task_index"] + [
            c for c in (self.spec.action_key, self.spec.state_key) if c] + [
            c for c in self.cameras if not self.is_video(c)]
        seen = set()
        for ep in self.episodes:
            path = self.data_file(ep)
            if path not in seen:
                seen.add(path)
                check_parquet(self._pq, path, cols)
            for cam in self.cameras:
                if self.is_video(cam):
                    vpath = self.video_file(ep, cam)[0]
                    if vpath not in seen:
                        seen.add(vpath)
                        if not os.path.isfile(vpath):
                            raise FileNotFoundError(
                                f"{self.root}: episode {ep['episode_index']}'s video of {cam} is missing "
                                f"({vpath}); re-download or re-encode the dataset's videos")
                        check_mp4(vpath)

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
            try:
                cols = [c for c in self._pq.read_schema(path).names if not c.startswith("stats/")]
            except (OSError, ValueError) as e:
                raise ValueError(f"{path}: the episodes parquet file does not read ({_short(e)}): {_FIX}") from None
            rows += _read_parquet(self._pq, path, cols, "episodes file").to_pylist()  # not LeRobot's stats
        return sorted(rows, key=lambda e: int(e["episode_index"]))

    def _tasks(self) -> Dict[int, str]:
        if self.version == "v2.1":
            return {int(t["task_index"]): str(t["task"])
                    for t in _read_jsonl(os.path.join(self.root, "meta", "tasks.jsonl"))}
        path = os.path.join(self.root, "meta", "tasks.parquet")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"LeRobot v3.0 dataset {self.root} has no meta/tasks.parquet")
        table = _read_parquet(self._pq, path, None, "tasks file")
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
        table = _read_parquet(self._pq, path, cols, "data file")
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
        try:
            times, frames, ended = decode_segment(path, float(query.min()), float(query.max()))
        except Exception as err:  # PyAV's errors (av.InvalidDataError, ...) for a damaged file
            raise ValueError(f"{path}: episode {e}'s video of {camera} does not decode ({_short(err)}): "
                             f"re-download or re-encode the video") from None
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
                out[cam] = (self.video(episode_id, cam, out["timestamp"]) if self.is_video(cam)
                            else self.images(episode_id, cam, out["frame_index"]))
        return out

    def images(self, episode_id: int, camera: str, frame_index: np.ndarray) -> np.ndarray:
        """An image feature's frames (PNG / JPEG bytes in the parquet rows) at one episode's
        frame_index values: "T H W 3" uint8."""
        import io

        from PIL import Image

        ep = self.episodes[episode_id]
        e, path = ep["episode_index"], self.data_file(ep)
        table = _read_parquet(self._pq, path, ["episode_index", "frame_index", camera], "data file")
        sel = np.flatnonzero(table.column("episode_index").to_numpy() == e)
        by_frame = dict(zip(table.column("frame_index").to_numpy()[sel].tolist(), sel.tolist()))
        cells = table.column(camera).combine_chunks()
        out = []
        for fi in np.asarray(frame_index).tolist():
            cell = cells[by_frame[fi]].as_py() if fi in by_frame else None
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            if not data:
                raise ValueError(f"{path}: episode {e} frame {fi}: {camera} holds no image bytes (path "
                                 f"{cell.get('path') if isinstance(cell, dict) else None!r}); LeRobot embeds "
                                 f"images in the parquet: re-save the dataset with its images embedded")
            try:
                with Image.open(io.BytesIO(data)) as im:
                    out.append(np.asarray(im.convert("RGB")))
            except Exception as err:  # PIL raises many types for a damaged image
                raise ValueError(f"{path}: episode {e} frame {fi}: the {camera} image does not decode "
                                 f"({_short(err)}): {_FIX}") from None
        x = np.stack(out)
        want = self.image_shape(camera == self.spec.wrist_key and camera != self.spec.image_key)
        if x.shape[1:] != want:
            raise ValueError(f"{self.root}: episode {e}: {camera} images are {x.shape[1:]}, info.json says {want}")
        return x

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
