"""The one transform pipeline shared by training and inference (evaluator, export, deploy).

A restored policy must see exactly what it was trained on, so both directions live here:

  train_batch(batch, rng)   loader batch -> (Observation, targets), augmentation on the device
  inference_obs(images, instructions, proprio)   camera frames -> Observation (0.9-area centre
                            crop when training used the random 0.9-area crop, OpenVLA's rule)
  unnormalize_actions(x)    model output "B K D" (normalized) -> raw action units

Normalization is BOUNDS_Q99 with each example's own dataset statistics (`dataset_index` selects
them), the gripper not normalized; discrete targets are evla_jax.actions.bins.encode of the
normalized actions. Images reach the model as float32 in [0, 1].

No TensorFlow here (deploy imports this file): images are resized, cropped and augmented in JAX
(evla_jax.data.augment), whose resize and crops match the loader's TensorFlow ops.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.actions import bins
from evla_jax.actions.normalize import normalize, unnormalize
from evla_jax.actions.tokenizer import build_tokens
from evla_jax.data import augment as aug
from evla_jax.data.statistics import DatasetStatistics, save_statistics
from evla_jax.types import Observation

PROPRIO_DIM = 8
# the proprio's dims (sim/kinematics.proprio): the eef position, its ZYX euler angles, the two fingers
PROPRIO_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "finger_l", "finger_r")


def _get(config, names, what):
    for n in names:
        if isinstance(config, dict) and n in config:
            return config[n]
        if hasattr(config, n):
            return getattr(config, n)
    raise AttributeError(
        f"model config {type(config).__name__} has none of {list(names)} ({what}); build "
        f"PolicyTransform(...) with explicit arguments instead"
    )


@functools.partial(jax.jit, static_argnames=("size", "cfg", "scale", "vocab", "use_wrist", "use_proprio",
                                             "proprio_noise"))
def _device_batch(images, wrist, actions, proprio, ds_idx, rng, st, *, size, cfg, scale, vocab, use_wrist,
                  use_proprio, proprio_noise=0.0):
    """Loader arrays -> model inputs and targets. Images: augmented with `cfg` (training), else the
    eval centre crop of `scale` (what a restored policy sees; 1.0 = none). proprio_noise > 0
    (training only): N(0, proprio_noise^2) added to the normalized proprio's normalized dims;
    proprio_noise is one std for every dim or a tuple of PROPRIO_DIM stds."""
    k_img, k_wrist = jax.random.split(rng)

    def image_path(x, key):
        return aug.augment(aug.resize_like_loader(x, size), key, cfg) if cfg is not None else \
            inference_images(x, size, scale)

    out = {"image": image_path(images, k_img)}
    out["wrist_image"] = image_path(wrist, k_wrist) if use_wrist else None
    q01, q99, mask = st["a_q01"][ds_idx][:, None], st["a_q99"][ds_idx][:, None], st["a_mask"][ds_idx][:, None]
    a = normalize(actions, q01, q99, mask)
    out["actions"], out["action_ids"] = a, bins.encode(a, vocab)
    out["proprio"] = (normalize(proprio, st["p_q01"][ds_idx], st["p_q99"][ds_idx], st["p_mask"][ds_idx])
                      if use_proprio else None)
    if use_proprio and np.any(np.asarray(proprio_noise) > 0):  # its own key: the image keys stay a plain run's
        noise = jax.random.normal(jax.random.fold_in(rng, 7), out["proprio"].shape, jnp.float32)
        std = jnp.asarray(proprio_noise, jnp.float32)
        out["proprio"] = out["proprio"] + std * noise * st["p_mask"][ds_idx].astype(jnp.float32)
    return out


def proprio_noise_stds(std: float, dims: str = "") -> Union[float, Tuple[float, ...]]:
    """config.data.proprio_noise / proprio_noise_dims -> PolicyTransform's proprio_noise: `std` on
    every dim ("") or on the comma-separated dims named (PROPRIO_NAMES), 0 on the others."""
    names = [d.strip() for d in dims.split(",") if d.strip()]
    if not names:
        return float(std)
    bad = [d for d in names if d not in PROPRIO_NAMES]
    if bad:
        raise ValueError(f"proprio_noise_dims names {bad}, not proprio dims; use some of {', '.join(PROPRIO_NAMES)}")
    return tuple(float(std) if n in names else 0.0 for n in PROPRIO_NAMES)


# ----------------------------------------------------------------------------- the inference transform
# (pure and traceable: the evaluator's VLAPolicy, the exported program and PolicyTransform.inference_obs
# all run these, so what a restored policy sees is written once)

def inference_images(images, size: int, crop_scale: float):
    """Camera frames uint8 "B H W 3" (any size) -> float32 [0, 1] "B size size 3": the loader's
    resize, then the eval centre crop of `crop_scale` of the area (1.0: none)."""
    return aug.center_crop(aug.resize_like_loader(images, size), crop_scale)


def statistics_arrays(statistics: DatasetStatistics) -> dict:
    """One dataset's statistics as the float32 / bool arrays inference_observation and
    unnormalization take: a_q01, a_q99, a_mask (actions), p_q01, p_q99, p_mask (proprio)."""
    a, p = statistics.action, statistics.proprio
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return {"a_q01": f(a.q01), "a_q99": f(a.q99), "a_mask": jnp.asarray(a.mask), "p_q01": f(p.q01),
            "p_q99": f(p.q99), "p_mask": jnp.asarray(p.mask)}


def inference_observation(obs: dict, tokens, stats: dict, *, image_size: int, crop_scale: float,
                          use_proprio: bool, use_wrist: bool) -> Observation:
    """Raw observations {"image", "wrist_image", "proprio" (UNnormalized)} and the prompt's
    (tokens, token_mask, action_start) -> the model's Observation, with `stats`'
    p_q01 / p_q99 / p_mask (statistics_arrays) for the BOUNDS_Q99 proprio normalization."""
    if obs.get("image") is None:
        raise ValueError("the VLA needs camera images: render the env (needs_images=True)")
    prep = lambda im: inference_images(im, image_size, crop_scale)  # noqa: E731
    proprio = normalize(obs["proprio"], stats["p_q01"], stats["p_q99"], stats["p_mask"]) if use_proprio else None
    tok, mask, start = tokens
    return Observation(image=prep(obs["image"]), tokens=tok, token_mask=mask, action_start=start,
                       wrist_image=prep(obs["wrist_image"]) if use_wrist else None, proprio=proprio)


_inference_images = jax.jit(inference_images, static_argnames=("size", "crop_scale"))


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyTransform:
    """image_size S, chunk K, action_dim D, vocab_size (the base vocabulary whose last 256 ids are
    the bins: 32000 for Llama-2), max_len (token length L), one DatasetStatistics per dataset
    (in the loader's dataset_index order), a prompt tokenizer (evla_jax.actions.tokenizer)."""

    image_size: int
    chunk: int
    action_dim: int
    vocab_size: int
    max_len: int
    statistics: Tuple[DatasetStatistics, ...]
    tokenizer: Any
    augment: Optional[aug.AugmentConfig] = aug.AugmentConfig()
    use_wrist: bool = False
    use_proprio: bool = True
    waypoint: bool = False  # the model's waypoint_head: emit the auxiliary target (loss.waypoint_weight)
    object_pos: int = 0  # the model's object_head (3 or 6): emit the object target (loss.object_weight)
    prompt: str = "openvla"  # the prompt layout (actions/tokenizer.py PROMPTS), the model config's
    # training only: the std of Gaussian noise on the normalized proprio (its normalized dims), so
    # the arm's pose is known only roughly and the last centimetres must come from the image; one
    # std for every dim, or one per dim (PROPRIO_NAMES order; `proprio_noise_stds` builds it)
    proprio_noise: Union[float, Tuple[float, ...]] = 0.0

    def __post_init__(self):
        pn = self.proprio_noise
        if isinstance(pn, (list, tuple, np.ndarray)):
            pn = tuple(float(v) for v in np.ravel(pn))
            if len(pn) != PROPRIO_DIM:
                raise ValueError(f"proprio_noise has {len(pn)} stds; give one float or {PROPRIO_DIM} "
                                 f"(one per proprio dim: {', '.join(PROPRIO_NAMES)})")
        else:
            pn = float(pn)
        if not all(v >= 0 for v in np.atleast_1d(pn)):
            raise ValueError(f"proprio_noise={self.proprio_noise} must be >= 0 (the std, in normalized units)")
        object.__setattr__(self, "proprio_noise", pn)
        if int(self.object_pos) not in (0, 3, 6):
            raise ValueError(f"object_pos={self.object_pos}: use 0 (no object head), 3 or 6 (the model's object_head)")
        st = self.statistics
        st = (st,) if isinstance(st, DatasetStatistics) else tuple(st)
        if not st:
            raise ValueError("PolicyTransform needs the statistics of at least one dataset")
        for s in st:
            s.check(action_dim=self.action_dim, proprio_dim=PROPRIO_DIM)
        object.__setattr__(self, "statistics", st)
        if self.augment is not None:
            a = self.augment
            object.__setattr__(self, "augment", dataclasses.replace(
                a, contrast=tuple(a.contrast), saturation=tuple(a.saturation)))
        stack = lambda f: jnp.asarray(np.stack([f(s) for s in st]))  # noqa: E731
        object.__setattr__(self, "_st", {
            "a_q01": stack(lambda s: s.action.q01), "a_q99": stack(lambda s: s.action.q99),
            "a_mask": stack(lambda s: s.action.mask), "p_q01": stack(lambda s: s.proprio.q01),
            "p_q99": stack(lambda s: s.proprio.q99), "p_mask": stack(lambda s: s.proprio.mask),
        })

    @classmethod
    def from_config(cls, config, statistics, tokenizer, **overrides) -> "PolicyTransform":
        """From a model config (attributes image_size, chunk, action_dim, base vocab, max_tokens)."""
        kw = dict(
            image_size=_get(config, ("image_size", "img_size", "resolution"), "image size"),
            chunk=_get(config, ("chunk", "chunk_len", "action_chunk", "num_actions_chunk"), "K"),
            action_dim=_get(config, ("action_dim", "num_action_dims"), "D"),
            vocab_size=_get(config, ("bin_vocab_size", "base_vocab_size", "vocab_size"), "bins' vocab"),
            max_len=_get(config, ("max_tokens", "max_len", "text_len"), "token length"),
        )
        for name, keys in (("use_wrist", ("use_wrist", "wrist_image")), ("use_proprio", ("use_proprio",)),
                           ("waypoint", ("waypoint_head",)), ("object_pos", ("object_head",))):
            try:
                v = _get(config, keys, name)
                kw[name] = int(v or 0) if name == "object_pos" else bool(v)  # the head's 3 or 6 numbers
            except AttributeError:
                pass
        try:
            kw["prompt"] = str(_get(config, ("prompt",), "prompt"))
        except AttributeError:
            pass
        kw.update(overrides)
        return cls(statistics=statistics, tokenizer=tokenizer, **kw)

    # -- helpers --------------------------------------------------------------------------------
    @property
    def dataset_names(self) -> Tuple[str, ...]:
        return tuple(s.name for s in self.statistics)

    @property
    def eval_crop_scale(self) -> float:
        return self.augment.crop_scale if self.augment is not None else 1.0

    def check_datasets(self, names: Sequence[str]) -> None:
        """Raise unless the loader's datasets (in dataset_index order) are these statistics'."""
        if tuple(names) != self.dataset_names:
            raise ValueError(
                f"the loader reads {list(names)} but the statistics are of {list(self.dataset_names)} "
                f"(same order needed: dataset_index selects the statistics)"
            )

    def _dataset(self, dataset: Union[int, str]) -> int:
        if isinstance(dataset, str):
            if dataset not in self.dataset_names:
                raise KeyError(f"no statistics for {dataset!r}; have {list(self.dataset_names)}")
            return self.dataset_names.index(dataset)
        if not 0 <= int(dataset) < len(self.statistics):
            raise IndexError(f"dataset {dataset} outside the {len(self.statistics)} statistics")
        return int(dataset)

    def tokenize(self, instructions: Sequence[str]):
        tokens, mask, start = build_tokens(
            self.tokenizer, list(instructions), self.chunk * self.action_dim, self.max_len, prompt=self.prompt)
        return jnp.asarray(tokens), jnp.asarray(mask), jnp.asarray(start)

    def save_statistics(self, path: str) -> str:
        """dataset_statistics.json (OpenVLA's layout) for the checkpoint folder."""
        return save_statistics(self.statistics, path)

    # -- training -------------------------------------------------------------------------------
    def train_batch(self, batch: dict, rng) -> Tuple[Observation, dict]:
        """Loader batch -> (Observation, targets: actions "B K D" normalized float32, action_ids
        "B K D" int32, pad_mask "B K" bool; waypoint "B 3" when `waypoint` is on and the batch has
        one: without it the loss says what is missing). Augments on the
        default device. Also traceable inside a jit (the device-resident path, data/device.py)
        when the batch holds tokens / token_mask / action_start instead of instruction strings."""
        return self._batch(batch, rng, self.augment, self.proprio_noise)

    def eval_batch(self, batch: dict) -> Tuple[Observation, dict]:
        """A loader batch as a restored policy sees it: the inference image path (resize + the eval
        centre crop, no augmentation) with train_batch's targets. Held-out validation uses it."""
        return self._batch(batch, jax.random.PRNGKey(0), None)

    def _batch(self, batch: dict, rng, augment, proprio_noise=0.0) -> Tuple[Observation, dict]:
        actions = batch["actions"]
        b, k, d = actions.shape
        if (k, d) != (self.chunk, self.action_dim):
            raise ValueError(f"batch actions are {actions.shape}, the model wants (B, {self.chunk}, {self.action_dim})")
        ds_idx = batch.get("dataset_index", np.zeros((b,), np.int32))
        try:
            ds_idx = np.asarray(ds_idx)
        except jax.errors.TracerArrayConversionError:  # drawn inside a jit: data/device.py checked them
            pass
        else:
            if ds_idx.size and (ds_idx.min() < 0 or ds_idx.max() >= len(self.statistics)):
                raise ValueError(f"dataset_index {ds_idx.max()} has no statistics (have {len(self.statistics)})")
        if self.use_wrist and "wrist_image" not in batch:
            raise KeyError("use_wrist=True but the batch has no wrist_image: make_dataset(..., wrist=True)")
        out = _device_batch(
            batch["image"], batch.get("wrist_image") if self.use_wrist else None, actions,
            batch["proprio"] if self.use_proprio else None, jnp.asarray(ds_idx), rng, self._st,
            size=self.image_size, cfg=augment, scale=self.eval_crop_scale, vocab=self.vocab_size,
            use_wrist=self.use_wrist, use_proprio=self.use_proprio, proprio_noise=proprio_noise)
        if "tokens" in batch:  # already tokenized (data/device.py: rows of this tokenize's table)
            tokens, mask, start = batch["tokens"], batch["token_mask"], batch["action_start"]
        else:
            tokens, mask, start = self.tokenize(batch["instruction"])
        obs = Observation(image=out["image"], tokens=tokens, token_mask=mask, action_start=start,
                          wrist_image=out["wrist_image"], proprio=out["proprio"])
        targets = {"actions": out["actions"], "action_ids": out["action_ids"],
                   "pad_mask": jnp.asarray(batch["pad_mask"], dtype=bool)}
        if self.waypoint and "waypoint" in batch:  # the auxiliary target, in the normalized proprio's units
            targets["waypoint"] = self._waypoint_units(batch["waypoint"], ds_idx)
        if self.object_pos:  # training only: the simulator's object (and target), dataset-normalized
            if "object_pos" not in batch:
                raise KeyError("the model has an object head (train.aux_object_weight > 0) but the batch has no "
                               "object_pos: the dataset was collected without it. Collect it again with "
                               "collect.record_object=True (under another data.datasets name), or set "
                               "train.aux_object_weight=0")
            targets["object_pos"] = self._object_units(batch["object_pos"], ds_idx)
        return obs, targets

    def _object_units(self, object_pos, ds_idx):
        """Object (and target) positions "B 3|6" (m, the arm's base frame, as the proprio's eef xyz)
        -> the normalized proprio's xyz scale: 2 (p - q01) / (q99 - q01) - 1 with each dataset's
        first three proprio dims, so the workspace the gripper covers maps to about [-1, 1]."""
        st = self._st
        ds = jnp.asarray(ds_idx)
        lo, span = st["p_q01"][ds, :3], (st["p_q99"] - st["p_q01"])[ds, :3]
        p = jnp.asarray(object_pos, jnp.float32)
        if p.ndim != 2 or p.shape[1] < self.object_pos:
            raise ValueError(f"object_pos is {p.shape}, the object head wants 'B {self.object_pos}' (or more)")
        p = p[:, : self.object_pos].reshape(p.shape[0], -1, 3)  # "B 1|2 3": the object (and its target)
        return (2.0 * (p - lo[:, None]) / jnp.maximum(span[:, None], 1e-6) - 1.0).reshape(p.shape[0], -1)

    def _waypoint_units(self, waypoint, ds_idx):
        """Waypoint offsets "B 3" (raw proprio units) -> the normalized proprio's scale, 2 / (q99 - q01)
        of each dataset's first three proprio dims (BOUNDS_Q99 maps that range to [-1, 1])."""
        st = self._st
        span = (st["p_q99"] - st["p_q01"])[jnp.asarray(ds_idx), :3]
        return jnp.asarray(waypoint, jnp.float32) * 2.0 / jnp.maximum(span, 1e-6)

    # -- inference ------------------------------------------------------------------------------
    def _images(self, images, what: str):
        images = np.asarray(images) if not isinstance(images, jax.Array) else images
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(f"{what} must be uint8 'B H W 3', got {images.dtype} {images.shape}")
        return _inference_images(images, size=self.image_size, crop_scale=self.eval_crop_scale)

    def inference_obs(self, images, instructions: Sequence[str], proprio=None, wrist_images=None,
                      dataset: Union[int, str] = 0) -> Observation:
        """Camera frames (uint8 "B H W 3", any size) + instructions -> Observation."""
        if isinstance(instructions, str):
            instructions = [instructions]
        if not isinstance(images, jax.Array):
            images = np.asarray(images)
        if images.ndim != 4 or len(instructions) != images.shape[0]:
            raise ValueError(f"{len(instructions)} instructions for images of shape {images.shape} "
                             f"(want uint8 'B H W 3' and one instruction per image)")
        k = self._dataset(dataset)
        wrist = None
        if self.use_wrist:
            if wrist_images is None:
                raise ValueError("the policy was trained with a wrist image: pass wrist_images")
            wrist = self._images(wrist_images, "wrist_images")
        p = None
        if self.use_proprio and proprio is not None:
            s = self.statistics[k].proprio
            p = normalize(jnp.asarray(proprio, jnp.float32), s.q01, s.q99, s.mask)
        tokens, mask, start = self.tokenize(instructions)
        return Observation(image=self._images(images, "images"), tokens=tokens, token_mask=mask,
                           action_start=start, wrist_image=wrist, proprio=p)

    def unnormalize_actions(self, x, dataset: Union[int, str] = 0):
        """Normalized actions "... D" (either head's output) -> raw units of `dataset`."""
        s = self.statistics[self._dataset(dataset)].action
        return unnormalize(x, s.q01, s.q99, s.mask)

    def normalize_actions(self, x, dataset: Union[int, str] = 0):
        s = self.statistics[self._dataset(dataset)].action
        return normalize(x, s.q01, s.q99, s.mask)

    def example_batch(self, batch_size: int = 1) -> dict:
        """A loader-shaped batch of zeros (to shape-check a restored model before real data)."""
        s, b = self.image_size, batch_size
        batch = {
            "image": np.zeros((b, s, s, 3), np.uint8),
            "proprio": np.zeros((b, PROPRIO_DIM), np.float32),
            "actions": np.zeros((b, self.chunk, self.action_dim), np.float32),
            "pad_mask": np.ones((b, self.chunk), bool),
            "instruction": ["do something"] * b,
            "dataset_index": np.zeros((b,), np.int32),
        }
        if self.use_wrist:
            batch["wrist_image"] = np.zeros((b, s, s, 3), np.uint8)
        return batch
