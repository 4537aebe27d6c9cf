"""RLDS episode writer: one episode at a time into a real tensorflow-datasets dataset, atomically.

Used by the simulator's collector (evla_jax.sim.collect) and the arm's recorder. The layout is
LIBERO's ("modified LIBERO RLDS", what OpenVLA-OFT trains on):

  steps/observation/image        "T S S 3" uint8, JPEG (or PNG) encoded
  steps/observation/wrist_image  same, only when wrist=True
  steps/observation/state        "T 8" float32   (EEF xyz, EEF axis-angle/Euler, 2 gripper dims)
  steps/observation/joint_state  "T J" float32   (J = joint_dim, 7 as LIBERO; a 6-joint arm's
                                                  joint_state is zero-padded to 7 unless joint_dim=6)
  steps/observation/object_pos   "T 6" float32, only when object_pos=True: the simulator's
                                 manipulated object and its target (m, the arm's base frame;
                                 sim/object_state.py), a training-only auxiliary target
  steps/action "T 7" float32, steps/reward, steps/discount "T" float32,
  steps/is_first, is_last, is_terminal "T" bool, steps/language_instruction text,
  episode_metadata/file_path text

Atomic: everything is written under a hidden temporary folder inside data_dir and moved to
data_dir/name/version with one rename on close(); an exception inside the `with` block (or a crash)
leaves nothing at the destination, and the next writer of that name removes what a killed one left. Read back with tfds.builder_from_directory(data_dir/name/version).
"""

from __future__ import annotations

import json
import os
import shutil
from typing import Optional

import numpy as np

from evla_jax import atomic
from evla_jax.data._tf import tfds as _tfds


OBJECT_POS_DIM = 6  # sim/object_state.DIMS (data/ knows nothing of sim/)


def libero_features(image_size: int, wrist: bool, joint_dim: int = 7, encoding: str = "jpeg",
                    object_pos: bool = False):
    """tfds FeaturesDict of LIBERO's RLDS layout (image_size x image_size images)."""
    tfds = _tfds()
    img = dict(shape=(image_size, image_size, 3), dtype=np.uint8, encoding_format=encoding)
    obs = {"image": tfds.features.Image(**img, doc="Main camera RGB observation.")}
    if wrist:
        obs["wrist_image"] = tfds.features.Image(**img, doc="Wrist camera RGB observation.")
    obs["state"] = tfds.features.Tensor(
        shape=(8,), dtype=np.float32, doc="Robot EEF state (6D pose, 2D gripper)."
    )
    obs["joint_state"] = tfds.features.Tensor(
        shape=(joint_dim,), dtype=np.float32, doc="Robot joint angles."
    )
    if object_pos:
        obs["object_pos"] = tfds.features.Tensor(
            shape=(OBJECT_POS_DIM,), dtype=np.float32,
            doc="Simulator state (training only): manipulated object xyz, its target xyz, base frame (m).")
    scalar = tfds.features.Scalar
    steps = {
        "observation": tfds.features.FeaturesDict(obs),
        "action": tfds.features.Tensor(shape=(7,), dtype=np.float32, doc="Robot EEF action."),
        "discount": scalar(dtype=np.float32, doc="Discount if provided, default to 1."),
        "reward": scalar(dtype=np.float32, doc="Reward if provided, 1 on final step for demos."),
        "is_first": scalar(dtype=np.bool_, doc="True on first step of the episode."),
        "is_last": scalar(dtype=np.bool_, doc="True on last step of the episode."),
        "is_terminal": scalar(dtype=np.bool_, doc="True on last step of the episode if terminal."),
        "language_instruction": tfds.features.Text(doc="Language Instruction."),
    }
    return tfds.features.FeaturesDict(
        {
            "steps": tfds.features.Dataset(steps),
            "episode_metadata": tfds.features.FeaturesDict(
                {"file_path": tfds.features.Text(doc="Path to the original data file.")}
            ),
        }
    )


def check_episode(steps: dict, image_size: int, wrist: bool, joint_dim: int = 7, index: int = 0) -> dict:
    """One episode's step arrays (the keys of the module docstring) -> the arrays as stored:
    dtypes fixed, defaults filled (joint_state zeros and padding, reward 1 on the last step,
    discount 1, is_first / is_last / is_terminal), every shape and value checked. The writer and
    the in-memory dataset (memory.py) both store exactly this. `index` only labels errors."""
    missing = [k for k in ("image", "state", "action", "language_instruction") if k not in steps]
    has_wrist = steps.get("wrist_image") is not None
    if wrist and not has_wrist:
        missing.append("wrist_image")
    if has_wrist and not wrist:
        raise ValueError("wrist_image given but this writer was made with wrist=False: pass "
                         "wrist=True to EpisodeWriter to keep it (or drop the key)")
    if missing:
        raise KeyError(f"episode lacks {missing}; got keys {sorted(steps)}")
    action = np.asarray(steps["action"], dtype=np.float32)
    t_len = action.shape[0] if action.ndim == 2 else -1
    if action.ndim != 2 or action.shape[1] != 7 or t_len < 1:
        raise ValueError(f"action must be 'T 7' float32 with T >= 1, got shape {action.shape}")

    def arr(key, shape, dtype, default=None):
        if key not in steps or steps[key] is None:
            return default
        x = np.asarray(steps[key])
        if x.shape != shape:
            raise ValueError(f"{key} has shape {x.shape}, expected {shape} (T={t_len})")
        return x.astype(dtype)

    s = int(image_size)
    out = {
        "image": arr("image", (t_len, s, s, 3), np.uint8),
        "state": arr("state", (t_len, 8), np.float32),
        "action": action,
    }
    for key in ("image", "wrist_image"):
        if steps.get(key) is not None and np.asarray(steps[key]).dtype != np.uint8:
            raise ValueError(f"{key} must be uint8 0..255, got {np.asarray(steps[key]).dtype}")
    if wrist:
        out["wrist_image"] = arr("wrist_image", (t_len, s, s, 3), np.uint8)
    joints = steps.get("joint_state")
    if joints is None:
        joints = np.zeros((t_len, joint_dim), np.float32)
    joints = np.asarray(joints, dtype=np.float32)
    if joints.ndim != 2 or joints.shape[0] != t_len or joints.shape[1] > joint_dim:
        raise ValueError(f"joint_state has shape {joints.shape}, expected (T={t_len}, <= {joint_dim})")
    if joints.shape[1] < joint_dim:  # a 6-joint arm in LIBERO's 7-joint layout
        joints = np.pad(joints, ((0, 0), (0, joint_dim - joints.shape[1])))
    out["joint_state"] = joints
    last = np.zeros((t_len,), bool)
    last[-1] = True
    first = np.arange(t_len) == 0
    reward_default = last.astype(np.float32)
    out["reward"] = arr("reward", (t_len,), np.float32, reward_default)
    out["discount"] = arr("discount", (t_len,), np.float32, np.ones((t_len,), np.float32))
    out["is_first"] = arr("is_first", (t_len,), bool, first)
    out["is_last"] = arr("is_last", (t_len,), bool, last)
    out["is_terminal"] = arr("is_terminal", (t_len,), bool, out["is_last"])
    instr = steps["language_instruction"]
    if isinstance(instr, bytes):
        instr = instr.decode("utf-8")
    if not isinstance(instr, str):
        raise TypeError(f"language_instruction must be one str per episode, got {type(instr)}")
    out["language_instruction"] = instr
    if steps.get("object_pos") is not None:  # optional: the simulator's training-only target
        out["object_pos"] = arr("object_pos", (t_len, OBJECT_POS_DIM), np.float32)
        if not np.all(np.isfinite(out["object_pos"])):
            raise ValueError(f"object_pos holds NaN or inf values (episode {index})")
    for key in ("state", "action", "joint_state"):
        if not np.all(np.isfinite(out[key])):
            raise ValueError(f"{key} holds NaN or inf values (episode {index})")
    return out


def is_written_here(folder: str) -> bool:
    """A dataset version folder this writer wrote: its marker, or (written before the marker) its
    dataset_info.json with the description EpisodeWriter gives by default."""
    if atomic.has_marker(folder):
        return True
    try:
        with open(os.path.join(folder, "dataset_info.json")) as f:
            return "(evla_jax)" in json.load(f).get("description", "")
    except (OSError, ValueError, AttributeError):
        return False


class EpisodeWriter:
    """Streams episodes into data_dir/name/version; finalized atomically on close()/__exit__.

    EpisodeWriter(data_dir, name, image_size, wrist=False, version="1.0.0", *, joint_dim=7,
                  episodes_per_shard=32, encoding="jpeg", overwrite=False, object_pos=False)
    object_pos: store every episode's object_pos (then required of each episode).
    """

    def __init__(
        self,
        data_dir: str,
        name: str,
        image_size: int,
        wrist: bool = False,
        version: str = "1.0.0",
        *,
        joint_dim: int = 7,
        episodes_per_shard: int = 32,
        encoding: str = "jpeg",
        overwrite: bool = False,
        description: str = "",
        object_pos: bool = False,
    ):
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"dataset name {name!r} must be a plain folder name")
        if encoding not in ("jpeg", "png"):
            raise ValueError(f"encoding={encoding!r}: use 'jpeg' (as LIBERO) or 'png' (lossless)")
        if joint_dim not in (6, 7):
            raise ValueError(f"joint_dim={joint_dim}: use 7 (LIBERO's layout) or 6 (our arm)")
        self.data_dir = os.path.abspath(data_dir)
        self.name, self.version = name, str(version)
        self.image_size, self.wrist, self.joint_dim = int(image_size), bool(wrist), joint_dim
        self.overwrite, self.object_pos = overwrite, bool(object_pos)
        self.final_path = os.path.join(self.data_dir, name, self.version)
        if os.path.exists(self.final_path) and not overwrite:
            raise FileExistsError(
                f"{self.final_path} exists already: choose another name/version, or pass "
                f"overwrite=True to replace it when this writer closes"
            )
        # overwrite replaces only a dataset this writer wrote: said now, before any episode is run
        atomic.check_replace(self.final_path, True, is_written_here, what="dataset", flag="data_dir/name/version")
        os.makedirs(self.data_dir, exist_ok=True)
        # a killed writer's folder is removed here: the rerun starts clean (evla_jax/atomic.py)
        atomic.remove_stale(os.path.join(self.data_dir, name), tag=f"-{self.version}")
        self._tmp_root = atomic.tmp_sibling(os.path.join(self.data_dir, name), tag=f"-{self.version}")
        self._tmp_path = os.path.join(self._tmp_root, name, self.version)
        os.makedirs(self._tmp_path)
        tfds = _tfds()
        info = tfds.core.DatasetInfo(
            builder=tfds.core.DatasetIdentity(
                name=name, version=self.version, data_dir=self._tmp_path, module_name=""
            ),
            description=description or f"{name}: RLDS episodes in LIBERO's layout (evla_jax)",
            features=libero_features(self.image_size, self.wrist, joint_dim, encoding, self.object_pos),
        )
        self._writer = tfds.core.SequentialWriter(
            ds_info=info, max_examples_per_shard=int(episodes_per_shard)
        )
        self._writer.initialize_splits(["train"])
        self.num_episodes = 0
        self.num_steps = 0
        self._closed = False

    # -- episodes -------------------------------------------------------------------------------
    def _check(self, steps: dict) -> dict:
        if self._closed:
            raise RuntimeError(f"writer for {self.final_path} is closed; open a new EpisodeWriter")
        return check_episode(steps, self.image_size, self.wrist, self.joint_dim, self.num_episodes)

    def add_episode(self, steps: dict, file_path: Optional[str] = None) -> None:
        """Append one episode (arrays over its T steps); see the module docstring for the keys."""
        e = self._check(steps)
        if self.object_pos and "object_pos" not in e:
            raise KeyError("this writer stores object_pos (object_pos=True) but the episode has none: "
                           "collect with record_object=True, or make the writer with object_pos=False")
        t_len = e["action"].shape[0]
        obs_keys = ["image", "wrist_image"] if self.wrist else ["image"]
        obs_keys += ["object_pos"] if self.object_pos else []
        step_list = []
        for t in range(t_len):
            obs = {k: e[k][t] for k in obs_keys}
            obs["state"], obs["joint_state"] = e["state"][t], e["joint_state"][t]
            step_list.append(
                {
                    "observation": obs,
                    "action": e["action"][t],
                    "discount": e["discount"][t],
                    "reward": e["reward"][t],
                    "is_first": bool(e["is_first"][t]),
                    "is_last": bool(e["is_last"][t]),
                    "is_terminal": bool(e["is_terminal"][t]),
                    "language_instruction": e["language_instruction"],
                }
            )
        meta = {"file_path": file_path or f"{self.name}/episode_{self.num_episodes:06d}"}
        self._writer.add_examples({"train": [{"steps": step_list, "episode_metadata": meta}]})
        self.num_episodes += 1
        self.num_steps += t_len

    # -- finalization ---------------------------------------------------------------------------
    def close(self) -> str:
        """Finalize: move the dataset to data_dir/name/version in one rename. Returns that path."""
        if self._closed:
            return self.final_path
        if self.num_episodes == 0:
            self.abort()
            raise ValueError(f"no episodes were added; nothing was written to {self.final_path}")
        self._writer.close_all()
        self._closed = True
        parent = os.path.dirname(self.final_path)
        os.makedirs(parent, exist_ok=True)
        if os.path.exists(self.final_path) and not self.overwrite:
            self.abort()
            raise FileExistsError(f"{self.final_path} appeared while writing; nothing replaced")
        atomic.write_marker(self._tmp_path, "evla_jax.data.write")  # what a later overwrite may replace
        try:
            atomic.swap_in(self._tmp_path, self.final_path, is_written_here, what="dataset",
                           flag="data_dir/name/version")
        finally:
            shutil.rmtree(self._tmp_root, ignore_errors=True)
        return self.final_path

    def abort(self) -> None:
        """Drop everything written so far; the destination is left as it was."""
        self._closed = True
        shutil.rmtree(self._tmp_root, ignore_errors=True)

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        self.close()
