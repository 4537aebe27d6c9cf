"""Load and run a policy folder written by evla_jax/export.py. Needs jax, numpy and safetensors:
no model, data or training code is imported (the deploy laptop and the policy server use this).

    policy = ExportedPolicy.load("exports/sim")          # checks versions and sha256 checksums
    session = policy.session()                           # one episode stream, batch 1
    step = session.infer(frame, "pick up the ball ...")  # frame "S S 3" uint8
    step.actions[:step.horizon]                          # execute these, then infer again
    session.reset()                                      # a new episode (ensembler counters)

The instruction is tokenized here on the host (evla_jax.actions.tokenizer, the same layout as
training); everything else (image preprocessing, the forward pass, unnormalization and the
ensembler) runs inside the exported artifact.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from typing import Optional, Sequence

import jax
import numpy as np

from evla_jax.actions import tokenizer as tok_lib

FORMAT_VERSION = 1
MANIFEST_FILE = "manifest.json"


class ExportError(RuntimeError):
    """The folder is not a usable exported policy (missing or corrupt files, other versions)."""


@dataclasses.dataclass(frozen=True)
class PolicyStep:
    """One inference for one environment (batch 1), numpy, unnormalized dataset units.

    actions "K D" (execute actions[:horizon]); horizon int; mad "K"; cont / disc "K D" (both
    heads' chunks); confidence "K D"; timing: ms of each stage (tokenize, device, total, and for
    a remote policy the server's own numbers)."""

    actions: np.ndarray
    horizon: int
    mad: np.ndarray
    cont: np.ndarray
    disc: np.ndarray
    confidence: np.ndarray
    timing: dict


# ----------------------------------------------------------------------------- params the file cannot hold
# safetensors has no int4 and (through NumPy) no float8 dtype. Those leaves are stored encoded and
# decoded here to the dtype the artifact's input aval names (manifest params.encoding: name -> kind):
#   "int4x2":     1-D uint8 of ceil(n/2) bytes, element 2i in the low nibble, 2i+1 in the high one
#                 (two's complement); the aval gives the shape.
#   "uint8_bits": the 8-bit float's bit patterns as uint8, same shape.
def encode_param(x) -> tuple[np.ndarray, Optional[str]]:
    """A host array safetensors can hold, and its encoding (None: stored as it is)."""
    import ml_dtypes

    x = np.asarray(x)
    if x.dtype == ml_dtypes.int4:
        v = x.astype(np.int8).ravel()
        if v.size % 2:
            v = np.concatenate([v, np.zeros(1, np.int8)])
        u = v.view(np.uint8) & 0xF
        return (u[0::2] | (u[1::2] << 4)).astype(np.uint8), "int4x2"
    if "float8" in x.dtype.name:
        return x.view(np.uint8), "uint8_bits"
    return x, None


def decode_param(stored: np.ndarray, encoding: Optional[str], shape, dtype) -> np.ndarray:
    """The inverse of encode_param, to the artifact's (shape, dtype)."""
    if encoding is None:
        return stored
    dtype = np.dtype(dtype)
    n = int(np.prod(shape))
    if encoding == "int4x2":
        if stored.dtype != np.uint8 or stored.size != (n + 1) // 2:
            raise ExportError(f"int4 parameter of shape {tuple(shape)} needs {(n + 1) // 2} packed bytes, "
                              f"the file holds {stored.size} {stored.dtype}")
        lo, hi = (stored & 0xF).astype(np.int8), (stored >> 4).astype(np.int8)
        v = np.stack([lo, hi], axis=-1).ravel()[:n]
        v = np.where(v >= 8, v - 16, v).astype(np.int8)  # sign of the 4-bit two's complement
        return v.reshape(shape).astype(dtype)
    if encoding == "uint8_bits":
        return stored.view(dtype).reshape(shape)
    raise ExportError(f"unknown parameter encoding {encoding!r}: the folder was written by a newer "
                      f"evla_jax; re-export it with this one")


def sha256_file(path: str) -> str:
    """The hex sha256 of a file (the manifest's check of every file export.py writes)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# What every manifest must hold (export.py writes them all), checked before anything is trusted:
# a manifest that lists no files would otherwise verify nothing.
_REQUIRED = {"format": int, "platforms": list, "files": dict, "model": dict, "policy": dict,
             "params": dict, "tokenizer": dict}
_REQUIRED_FILES = ("policy_step.jaxexport", "policy_init.jaxexport", "params.safetensors",
                   "dataset_statistics.json")


def _read_manifest(directory: str, path: str) -> dict:
    fix = f"re-export the policy (python -m evla_jax.export --checkpoint=RUN --out={directory} --overwrite)"
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"{path} is not valid JSON ({e}): the manifest is corrupt or truncated; {fix}") from None
    if not isinstance(manifest, dict):
        raise ExportError(f"{path} holds a JSON {type(manifest).__name__}, not an object: corrupt manifest; {fix}")
    if manifest.get("format") != FORMAT_VERSION:  # another layout: its keys may differ
        raise ExportError(f"{directory}: export format {manifest.get('format')!r}, this loader reads "
                          f"{FORMAT_VERSION}; re-export the checkpoint with this version of evla_jax")
    wrong = [f"{k} ({t.__name__})" for k, t in _REQUIRED.items() if not isinstance(manifest.get(k), t)]
    if wrong:
        raise ExportError(f"{path} lacks or mistypes {', '.join(wrong)}: corrupt manifest; {fix}")
    unlisted = [f for f in _REQUIRED_FILES if f not in manifest["files"]]
    bad = [f for f, info in manifest["files"].items()
           if not isinstance(info, dict) or not isinstance(info.get("sha256"), str)
           or not isinstance(info.get("bytes"), int) or os.sep in f or f.startswith(".")]
    if unlisted or bad:
        raise ExportError(f"{path}: no checksum entry for {unlisted} and malformed ones for {bad}: "
                          f"corrupt manifest; {fix}")
    for section, keys in (("model", ("chunk_len", "action_dim", "max_tokens", "use_proprio", "proprio_dim",
                                     "use_wrist", "name")),
                          ("policy", ("input_image_size", "action_mode", "dataset", "ensembler")),
                          ("params", ("file", "names")), ("tokenizer", ("kind",))):
        missing = [k for k in keys if k not in manifest[section]]
        if missing:
            raise ExportError(f"{path}: manifest section {section!r} lacks {missing}: corrupt manifest; {fix}")
    if manifest["params"]["file"] not in manifest["files"]:
        raise ExportError(f"{path}: the params file {manifest['params']['file']!r} has no checksum entry: "
                          f"corrupt manifest; {fix}")
    return manifest


def _positive_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v > 0


def _check_against_artifact(directory: str, manifest: dict, step_exp) -> None:
    """The manifest's sizes (frame side, tokens, chunk, action and proprio dims) are what the
    artifact's own input and output shapes say. The manifest is not covered by the checksums, so an
    edited one would otherwise fail deep inside the call as a JAX shape mismatch."""
    fix = (f"the manifest was edited or belongs to another export: re-export the policy "
           f"(python -m evla_jax.export --checkpoint=RUN --out={directory} --overwrite)")
    m, p = manifest["model"], manifest["policy"]
    sizes = {"policy.input_image_size": p["input_image_size"], "model.max_tokens": m["max_tokens"],
             "model.chunk_len": m["chunk_len"], "model.action_dim": m["action_dim"]}
    if m.get("use_proprio"):
        sizes["model.proprio_dim"] = m["proprio_dim"]
    bad = [f"{k}={v!r}" for k, v in sizes.items() if not _positive_int(v)]
    if bad:
        raise ExportError(f"{directory}/{MANIFEST_FILE}: {', '.join(bad)} must be positive integers; {fix}")
    try:
        (_, _, inputs), _ = jax.tree_util.tree_unflatten(step_exp.in_tree, step_exp.in_avals)
        _, outputs = jax.tree_util.tree_unflatten(step_exp.out_tree, step_exp.out_avals)
        have = {"policy.input_image_size": inputs["image"].shape[1], "model.max_tokens": inputs["tokens"].shape[1],
                "model.chunk_len": outputs["actions"].shape[1], "model.action_dim": outputs["actions"].shape[2]}
        if "model.proprio_dim" in sizes:
            have["model.proprio_dim"] = inputs["proprio"].shape[1] if "proprio" in inputs else None
        use = {"use_wrist": "wrist_image" in inputs, "use_proprio": "proprio" in inputs}
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise ExportError(f"{directory}: policy_step.jaxexport does not have the calling convention of "
                          f"evla_jax/export.py ({type(e).__name__}: {e}); re-export the policy") from None
    wrong = [f"{k}={sizes[k]} (the artifact's is {have[k]})" for k in have if have[k] != sizes[k]]
    wrong += [f"model.{k}={m.get(k)!r} (the artifact's is {v})" for k, v in use.items() if bool(m.get(k)) != v]
    if wrong:
        raise ExportError(f"{directory}/{MANIFEST_FILE} says {'; '.join(wrong)}: {fix}")


class ExportedPolicy:
    def __init__(self, directory: str, manifest: dict, step_exp, init_exp, params: list, tokenizer):
        self.directory, self.manifest = directory, manifest
        self._step = jax.jit(step_exp.call)
        self._init = jax.jit(init_exp.call)
        self.params = params
        self.tokenizer = tokenizer
        m, p = manifest["model"], manifest["policy"]
        self.chunk_len, self.action_dim = int(m["chunk_len"]), int(m["action_dim"])
        self.max_tokens = int(m["max_tokens"])
        self.prompt = str(m.get("prompt", "openvla"))  # artifacts made before the field: OpenVLA's
        self.use_proprio, self.proprio_dim = bool(m["use_proprio"]), int(m["proprio_dim"])
        self.use_wrist = bool(m["use_wrist"])
        self.input_size = int(p["input_image_size"])
        self.action_mode = p["action_mode"]
        self.dataset = p["dataset"]
        self.ensembler = p["ensembler"]

    @classmethod
    def load(cls, directory: str, verify: bool = True) -> "ExportedPolicy":
        from jax import export as jexport
        from safetensors.numpy import load_file

        path = os.path.join(directory, MANIFEST_FILE)
        if not os.path.isfile(path):
            raise ExportError(f"{directory!r} holds no {MANIFEST_FILE}: export a checkpoint first with "
                              f"`python -m evla_jax.export --checkpoint=DIR --out={directory}`")
        manifest = _read_manifest(directory, path)
        for fname, info in manifest["files"].items():
            fp = os.path.join(directory, fname)
            if not os.path.isfile(fp):
                raise ExportError(f"{directory}: {fname} is missing; copy the whole folder or re-export")
            if verify and (os.path.getsize(fp) != info["bytes"] or sha256_file(fp) != info["sha256"]):
                raise ExportError(f"{directory}: {fname} does not match its sha256 in the manifest "
                                  f"(truncated or modified copy?); copy it again or re-export")
        backend = jax.default_backend()
        plat = "cuda" if backend == "gpu" else backend
        if plat not in manifest["platforms"]:
            raise ExportError(f"{directory} was exported for {manifest['platforms']}, this process runs "
                              f"on {plat}: re-export with --platforms including {plat}")
        try:
            with open(os.path.join(directory, "policy_step.jaxexport"), "rb") as f:
                step_exp = jexport.deserialize(bytearray(f.read()))
            with open(os.path.join(directory, "policy_init.jaxexport"), "rb") as f:
                init_exp = jexport.deserialize(bytearray(f.read()))
        except Exception as e:
            made = manifest.get("versions", {}).get("jax")
            raise ExportError(f"{directory}: the artifact cannot be read by jax {jax.__version__} "
                              f"(written by jax {made}): {type(e).__name__}: {e}. Serialized exports "
                              f"have a compatibility window; re-export with this jax") from e
        _check_against_artifact(directory, manifest, step_exp)
        tensors = load_file(os.path.join(directory, manifest["params"]["file"]))
        names = manifest["params"]["names"]
        missing = [n for n in names if n not in tensors]
        if missing:
            raise ExportError(f"{directory}: params file lacks {len(missing)} tensors, e.g. {missing[:3]}")
        expected = step_exp.in_avals[:len(names)]
        enc = manifest["params"].get("encoding") or {}
        params = [jax.device_put(decode_param(tensors[n], enc.get(n), a.shape, a.dtype))
                  for n, a in zip(names, expected)]
        for n, x, aval in zip(names, params, expected):
            if tuple(x.shape) != tuple(aval.shape) or x.dtype != aval.dtype:
                raise ExportError(f"{directory}: parameter {n} is {x.shape} {x.dtype}, the artifact "
                                  f"expects {aval.shape} {aval.dtype}")
        t = manifest["tokenizer"]
        if t["kind"] == "byte":
            tokenizer = tok_lib.ByteTokenizer()
        elif t["kind"] == "builtin":
            tokenizer = tok_lib.get_tokenizer(t.get("name"))
        elif t["kind"] == "sentencepiece":
            tokenizer = tok_lib.LlamaTokenizer(os.path.join(directory, t["file"]))
        else:
            raise ExportError(f"{directory}: manifest names tokenizer kind {t['kind']!r}; this runtime "
                              f"reads byte, builtin and sentencepiece (an artifact from a newer evla-jax?)")
        return cls(directory, manifest, step_exp, init_exp, params, tokenizer)

    # ------------------------------------------------------------------ batched calls
    def tokenize(self, instructions: Sequence[str]):
        n = self.chunk_len * self.action_dim
        return tok_lib.build_tokens(self.tokenizer, list(instructions), n, self.max_tokens,
                                    prompt=self.prompt)

    def init_state(self, batch: int) -> list:
        return self._init(np.ones((batch,), bool))

    def step(self, ens_state: list, inputs: dict) -> tuple[list, dict]:
        """The raw batched call: see evla_jax/export.py for `inputs` and the outputs."""
        return self._step(self.params, ens_state, inputs)

    def session(self) -> "PolicySession":
        return PolicySession(self)


class PolicySession:
    """One environment's stream of inferences (batch 1) with its own ensembler state."""

    def __init__(self, policy: ExportedPolicy):
        self.policy = policy
        self.state = policy.init_state(1)
        self._reset, self._new_task = True, True
        self._tok_cache: tuple[str, tuple] | None = None

    def reset(self, new_task: bool = False):
        """Call at an episode's start (new_task: also the per-task AdaHorizon counter)."""
        self._reset = True
        self._new_task = self._new_task or new_task

    def infer(self, image: np.ndarray, instruction: str, proprio: Optional[np.ndarray] = None,
              wrist_image: Optional[np.ndarray] = None) -> PolicyStep:
        p = self.policy
        t0 = time.perf_counter()
        image = np.asarray(image)
        S = p.input_size
        if image.shape != (S, S, 3) or image.dtype != np.uint8:
            raise ValueError(f"the policy takes {S}x{S}x3 uint8 frames, got {image.shape} {image.dtype}: "
                             f"use deploy.camera.to_square(frame, {S})")
        if self._tok_cache is None or self._tok_cache[0] != instruction:
            self._tok_cache = (instruction, p.tokenize([instruction]))
        tokens, mask, start = self._tok_cache[1]
        inputs = dict(image=image[None], tokens=tokens, token_mask=mask, action_start=start,
                      query=np.ones((1,), bool), reset=np.array([self._reset]),
                      new_task=np.array([self._new_task]))
        if p.use_wrist:
            if wrist_image is None:
                raise ValueError("this policy takes a wrist image too: pass wrist_image")
            inputs["wrist_image"] = np.asarray(wrist_image, np.uint8)[None]
        if p.use_proprio:
            if proprio is None:
                raise ValueError(f"this policy takes proprio ({p.proprio_dim} floats): pass proprio")
            inputs["proprio"] = np.asarray(proprio, np.float32).reshape(1, p.proprio_dim)
        t1 = time.perf_counter()
        state, out = p.step(self.state, inputs)
        out = jax.device_get(out)
        t2 = time.perf_counter()
        self.state = state
        self._reset = self._new_task = False
        return PolicyStep(actions=np.asarray(out["actions"][0]), horizon=int(out["horizon"][0]),
                          mad=np.asarray(out["mad"][0]), cont=np.asarray(out["cont"][0]),
                          disc=np.asarray(out["disc"][0]), confidence=np.asarray(out["confidence"][0]),
                          timing={"tokenize_ms": (t1 - t0) * 1e3, "device_ms": (t2 - t1) * 1e3,
                                  "total_ms": (t2 - t0) * 1e3})
