"""Trajectory-level transforms (whole episodes, NumPy): gripper convention, proprio, action chunks.

These run once per episode, before frames are shuffled, as Octo and OpenVLA do: a chunk needs the
episode's future actions, which a shuffled frame no longer has. Images are not touched here (they
stay as stored, encoded bytes or raw arrays, until a frame is drawn). No TensorFlow, no JAX.
"""

from __future__ import annotations

import dataclasses
from typing import List, Optional

import numpy as np

from evla_jax.data.datasets import PROPRIO_DIM, DatasetSpec


def libero_gripper(actions: np.ndarray) -> np.ndarray:
    """LIBERO's raw gripper (-1 open .. +1 close) -> clip(0, 1) -> 1 - x: 1 = open, 0 = closed."""
    a = np.array(actions, dtype=np.float32, copy=True)
    a[..., -1] = 1.0 - np.clip(a[..., -1], 0.0, 1.0)
    return a


def proprio_from_state(state: Optional[np.ndarray], length: int, slices) -> np.ndarray:
    """Concatenate `slices` of the state into the 8-dim proprio, zero-padded; zeros without state."""
    out = np.zeros((length, PROPRIO_DIM), dtype=np.float32)
    if state is None:
        return out
    state = np.asarray(state, dtype=np.float32).reshape(length, -1)
    parts = [state[:, lo:hi] for lo, hi in slices]
    p = np.concatenate(parts, axis=1) if parts else np.zeros((length, 0), np.float32)
    if p.shape[1] > PROPRIO_DIM:
        raise ValueError(
            f"proprio_slices {slices} give {p.shape[1]} dims from a state of {state.shape[1]}; "
            f"the proprio has {PROPRIO_DIM}: fix the DatasetSpec's proprio_slices"
        )
    out[:, : p.shape[1]] = p
    return out


def chunk_actions(actions: np.ndarray, chunk: int):
    """Windows of `chunk` future actions from every step, indices past the end clamped to the last.

    Returns (chunks "T K D", pad_mask "T K" bool) where pad_mask[t, k] is True when step t+k is a
    real step of the episode and False where the last action was repeated to fill the window.
    """
    actions = np.asarray(actions)
    t_len = actions.shape[0]
    if chunk < 1:
        raise ValueError(f"chunk={chunk}: need at least one action per chunk")
    idx = np.arange(t_len)[:, None] + np.arange(chunk)[None, :]
    pad_mask = idx < t_len
    idx = np.minimum(idx, t_len - 1)
    return actions[idx], pad_mask


def waypoint_targets(actions: np.ndarray, proprio: np.ndarray) -> np.ndarray:
    """The next gripper waypoint of every step, relative to the gripper now ("T 3", proprio units).

    For step t: s = the first later step whose gripper command (the action's last dim, gripper-
    transformed: >= 0.5 open) differs from step t's, or the last step if none; the target is
    proprio[s, :3] - proprio[t, :3], where the arm will be when it next closes or opens the gripper
    (a pick: the object before the grasp, the place point after it). proprio[:, :3] is the
    end-effector position in every dataset of datasets.py (the sim, LIBERO, the arm). A training-only
    auxiliary target (loss.waypoint_weight): it asks the towers where the object is, in the units the
    approach needs, a stronger signal than the ~5 mm steps of the action chunk.
    """
    actions = np.asarray(actions, np.float32)
    pos = np.asarray(proprio, np.float32)[:, :3]
    t_len = actions.shape[0]
    if pos.shape[0] != t_len:
        raise ValueError(f"{pos.shape[0]} proprio rows for {t_len} actions")
    is_open = actions[:, -1] >= 0.5
    nxt = np.full(t_len, t_len - 1, np.int64)
    for t in range(t_len - 2, -1, -1):  # the step after t where the command flips, else nxt[t + 1]
        nxt[t] = t + 1 if is_open[t + 1] != is_open[t] else nxt[t + 1]
    return (pos[nxt] - pos).astype(np.float32)


@dataclasses.dataclass
class Episode:
    """One standardized episode: per-step arrays plus each step's stored image (encoded bytes
    from RLDS, a uint8 "S S 3" array from memory.MemoryDataset; the loader's frames() decodes)."""

    actions: np.ndarray  # "T D" float32, gripper-transformed, raw units
    chunks: np.ndarray  # "T K D" float32
    pad_mask: np.ndarray  # "T K" bool
    proprio: np.ndarray  # "T 8" float32
    instructions: List[bytes]  # T utf-8 strings
    images: List  # T stored images (bytes or uint8 arrays)
    wrist_images: Optional[List]
    episode_id: int
    waypoints: Optional[np.ndarray] = None  # "T 3" float32 (waypoint_targets)
    # "T 6" float32: the simulator's manipulated object and its target (m, base frame) at each
    # frame, when the dataset recorded them (steps/observation/object_pos); training only
    object_pos: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def standardize(spec: DatasetSpec, raw: dict, chunk: int, episode_id: int, wrist: bool) -> Episode:
    """Raw parsed RLDS episode (flat keys such as "steps/action") -> Episode."""
    actions = np.asarray(raw[f"steps/{spec.action_key}"], dtype=np.float32)
    t_len = actions.shape[0]
    actions = actions.reshape(t_len, -1)
    if actions.shape[1] != spec.action_dim:
        raise ValueError(
            f"dataset {spec.name!r} episode {episode_id}: actions have {actions.shape[1]} dims, the "
            f"spec says action_dim={spec.action_dim}"
        )
    if spec.gripper_transform == "libero":
        actions = libero_gripper(actions)
    state = raw.get(f"steps/observation/{spec.state_key}") if spec.state_key else None
    proprio = proprio_from_state(state, t_len, spec.proprio_slices)
    chunks, pad_mask = chunk_actions(actions, chunk)
    images = raw[f"steps/observation/{spec.image_key}"]
    wrist_images = raw[f"steps/observation/{spec.wrist_key}"] if wrist else None
    instr = raw[f"steps/{spec.language_key}"]
    for what, seq in (("images", images), ("instructions", instr), ("wrist images", wrist_images)):
        if seq is not None and len(seq) != t_len:
            raise ValueError(
                f"dataset {spec.name!r} episode {episode_id}: {len(seq)} {what} for {t_len} actions"
            )
    return Episode(
        actions=actions,
        chunks=chunks.astype(np.float32),
        pad_mask=pad_mask,
        proprio=proprio,
        instructions=list(instr),
        images=list(images),
        wrist_images=None if wrist_images is None else list(wrist_images),
        episode_id=episode_id,
        waypoints=waypoint_targets(actions, proprio),
        object_pos=_object_pos(raw, t_len, spec.name, episode_id),
    )


def _object_pos(raw: dict, t_len: int, name: str, episode_id: int) -> Optional[np.ndarray]:
    """steps/observation/object_pos as "T 6" float32, None when the dataset has none."""
    x = raw.get("steps/observation/object_pos")
    if x is None:
        return None
    x = np.asarray(x, np.float32).reshape(t_len, -1)
    return x
