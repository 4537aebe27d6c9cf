"""Shared by the benchmark scripts: random weights of sane scale in OUR model, the parity
metrics (KL of the LM-head distributions, relative errors) used to compare two implementations,
and the results record (date, command, machine; written atomically).
Importing this module does not touch the JAX backend (scripts set their XLA env first)."""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


# ---------------------------------------------------------------- results records
def record_header(script: str, argv=None, machine: str = "CPU only") -> dict:
    """date (UTC), the command that ran `script` (benchmarks/<script>, or a path from the
    repository root such as experiments/image/image_probe.py) with `argv` (default sys.argv[1:]),
    the card (JAX's first device) and the machine (processor, cores, `machine`)."""
    args = argv if argv is not None else sys.argv[1:]
    path = script if "/" in script else f"benchmarks/{script}"
    dev = jax.devices()[0]  # called once the benchmark has run: the backend is up already
    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": f"python {path} " + " ".join(args), "card": getattr(dev, "device_kind", dev.platform),
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores ({machine})"}


def write_record(path: str, rec: dict) -> None:
    """Write `rec` as JSON to `path` atomically (a temporary file in the same folder, renamed)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(rec, f, indent=1)
    os.replace(tmp, path)
    print(f"wrote {path}")


def append_record(path: str, rec: dict, indent: int = 1) -> None:
    """Append `rec` to the JSON list of records at `path` (created if missing; one earlier record
    that is not a list is kept as the first), written atomically (evla_jax.atomic.write_file)."""
    from evla_jax import atomic

    history = []
    if os.path.exists(path):
        with open(path) as f:
            history = json.load(f)
        history = history if isinstance(history, list) else [history]
    history.append(rec)

    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(history, f, indent=indent)

    atomic.write_file(path, write)
    print(f"appended to {path}")


# ---------------------------------------------------------------- random weights in our model
def _scale_rule(path: tuple, shape: tuple):
    """(mean, std) of one parameter, by name (same scales as torch_reference.randomize_)."""
    name = path[-1]
    if name == "scale":
        return 1.0, 0.1
    if name == "gamma":
        return 0.3, 0.1
    if name == "bias":
        return 0.0, 0.1
    if name == "lora_a":
        return 0.0, 1.0 / shape[-1]
    if name == "lora_b":
        return 0.0, 0.05
    if name == "kernel":
        fan_in = int(np.prod(shape[-4:-1])) if path[-2] == "patch_embed" else shape[-2]
        return 0.0, 1.0 / np.sqrt(fan_in)
    if name == "lm_head":
        return 0.0, 1.0 / np.sqrt(shape[0])
    return 0.0, 0.5  # embed_tokens, pos_embed, cls/reg tokens


# Quantized layouts drawn directly (models/quant.py, benchmarks that never build the bf16 model):
# qweight ~ round(N(0, q_std)) clipped to the format, w_scale = 1 / (sqrt(fan_in) * q_std), so
# that the dequantized weight has the kernels' std 1/sqrt(fan_in).
_Q_STD = {"int8": (40.0, 127.0), "int4": (2.3, 7.0), "float8_e4m3fn": (100.0, 448.0)}


def _q_kind(dtype) -> str:
    name = jnp.dtype(dtype).name
    if name not in _Q_STD:
        raise ValueError(f"no random rule for quantized weights of dtype {name}")
    return name


def random_state(cfg, seed: int):
    """(graphdef, state) with random values: drawn on the host for small models (no compiles), on
    the device for large ones (one small jitted draw per distinct shape; 7B never visits the host).
    Quantized serving layouts (cfg.weight_quant) are drawn directly in their own dtypes."""
    abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    graphdef, astate = nnx.split(abstract)
    leaves = list(nnx.to_flat_state(astate))
    qshape = {p[:-1]: v.get_value().shape for p, v in leaves if p[-1] == "qweight"}
    qdtype = {p[:-1]: v.get_value().dtype for p, v in leaves if p[-1] == "qweight"}
    n_params = sum(int(np.prod(v.get_value().shape)) for _, v in leaves)
    host = n_params < 200e6
    g = np.random.default_rng(seed)
    key = jax.random.key(seed, impl="unsafe_rbg")  # XLA's RngBitGenerator: cheap to compile
    draw = jax.jit(lambda k, m, s, shape, dtype: (m + s * jax.random.normal(k, shape, jnp.float32)).astype(dtype),
                   static_argnums=(3, 4))

    def _q(x, qmax, dtype):  # x float32 -> the quantized format (integers rounded)
        x = jnp.clip(x, -qmax, qmax)
        if jnp.issubdtype(dtype, jnp.integer):
            return jnp.round(x).astype(jnp.int8).astype(dtype)
        return x.astype(dtype)

    qdraw_dev = jax.jit(lambda k, s, qmax, shape, dtype: _q(s * jax.random.normal(k, shape, jnp.float32), qmax, dtype),
                        static_argnums=(3, 4))

    def qdraw(k, shape, dtype):
        s, qmax = _Q_STD[_q_kind(dtype)]
        if host:
            return _q(jnp.asarray(s * g.standard_normal(shape, dtype=np.float32)), qmax, dtype)
        return qdraw_dev(k, s, qmax, shape, dtype)

    flat = {}
    for i, (p, v) in enumerate(leaves):
        sds = v.get_value()
        if p[-1] == "qweight":
            flat[p] = v.replace(qdraw(jax.random.fold_in(key, i), tuple(sds.shape), sds.dtype))
            continue
        if p[-1] == "w_scale":
            s_q = _Q_STD[_q_kind(qdtype[p[:-1]])][0]
            value = 1.0 / (np.sqrt(qshape[p[:-1]][-1]) * s_q)
            flat[p] = v.replace(jnp.full(sds.shape, value, sds.dtype))
            continue
        m, s = _scale_rule(p, sds.shape)
        if host:
            x = jax.device_put((m + s * g.standard_normal(sds.shape, dtype=np.float32)).astype(sds.dtype))
        else:
            x = draw(jax.random.fold_in(key, i), m, s, tuple(sds.shape), sds.dtype)
        flat[p] = v.replace(x)
    return graphdef, nnx.from_flat_state(flat)


# ---------------------------------------------------------------- metrics
def _log_softmax(x):
    x = np.asarray(x, np.float64)
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def kl(ref_logits, logits) -> tuple[float, float]:
    """(mean, max) over rows of KL(softmax(ref) || softmax(ours)), in nats."""
    lp, lq = _log_softmax(ref_logits), _log_softmax(logits)
    k = (np.exp(lp) * (lp - lq)).sum(-1)
    return float(k.mean()), float(k.max())


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def compare(ours: dict, ref: dict, vocab: int) -> dict:
    lo = vocab - 256
    n = ref["disc_ids"].size
    kl_full = kl(ref["logits"], ours["logits"])
    kl_bins = kl(ref["logits"][:, :-1, lo:vocab], ours["logits"][:, :-1, lo:vocab])
    return dict(kl_mean=kl_full[0], kl_max=kl_full[1], kl_bins_mean=kl_bins[0], kl_bins_max=kl_bins[1],
                cont_rel=rel(ours["cont_actions"], ref["cont_actions"]),
                cont_max_abs=float(np.abs(ours["cont_actions"] - ref["cont_actions"]).max()),
                ids_equal=float((ours["disc_ids"] == ref["disc_ids"]).sum() / n),
                vision_rel=rel(ours["vision_features"], ref["vision_features"]),
                projector_rel=rel(ours["projected"], ref["projected"]),
                final_rel=rel(ours["llm_final"], ref["llm_final"]))
