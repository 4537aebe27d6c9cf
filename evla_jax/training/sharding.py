"""Device mesh and sharding rules (data x fsdp), as data.

The model code knows nothing of devices. Parameters are placed by a short list of
(regex on the parameter path -> PartitionSpec) rules; a parameter that no rule names is sharded
over "fsdp" along its largest axis that divides evenly (or replicated when none does, or when it is
small). Batches are split over both axes. The same code runs on GPU, TPU and CPU (virtual devices).
"""

from __future__ import annotations

import re
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

BATCH_AXES = ("data", "fsdp")
MIN_FSDP_SIZE = 2**18  # parameters smaller than this (norms, biases, LoRA) stay replicated

# (path regex, spec). Paths are "/"-joined parameter paths, e.g. "llm/layers/self_attn/q_proj/kernel".
DEFAULT_RULES: Sequence[tuple[str, P]] = (
    (r".*lora_[ab].*", P()),  # LoRA factors are small: replicate
)


def make_mesh(data: int = -1, fsdp: int = 1, devices=None) -> Mesh:
    """A ("data", "fsdp") mesh; -1 takes the devices left over by the other axis."""
    devices = list(devices if devices is not None else jax.devices())
    n = len(devices)
    if data == -1 and fsdp == -1:
        raise ValueError("at most one of data/fsdp may be -1")
    if data == -1:
        data = n // fsdp
    if fsdp == -1:
        fsdp = n // data
    if data * fsdp != n:
        raise ValueError(
            f"mesh data={data} x fsdp={fsdp} needs {data * fsdp} devices but {n} are visible: "
            f"choose sizes whose product is {n} (or -1 for one of them)")
    arr = np.asarray(devices).reshape(data, fsdp)
    return Mesh(arr, BATCH_AXES, axis_types=(AxisType.Auto, AxisType.Auto))


def path_str(path) -> str:
    """A pytree key path as "a/b/c" (checkpoints.path_key's names)."""
    from evla_jax.checkpoints import path_key

    return "/".join(path_key(path))


def _auto_spec(shape, fsdp_size: int, min_size: int = MIN_FSDP_SIZE) -> P:
    if fsdp_size <= 1 or int(np.prod(shape)) < min_size:
        return P()
    order = sorted(range(len(shape)), key=lambda i: -shape[i])
    for i in order:
        if shape[i] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[i] = "fsdp"
            return P(*spec)
    return P()


def param_specs(tree: Any, mesh: Mesh, rules: Sequence[tuple[str, P]] = DEFAULT_RULES,
                min_size: int = MIN_FSDP_SIZE) -> Any:
    """PartitionSpecs for every leaf of a parameter pytree (arrays or ShapeDtypeStructs)."""
    fsdp_size = mesh.shape["fsdp"]
    compiled = [(re.compile(r), s) for r, s in rules]

    def spec(path, leaf):
        shape = getattr(leaf, "shape", ())
        if len(shape) == 0:
            return P()
        name = path_str(path)
        for rx, s in compiled:
            if rx.fullmatch(name):
                return s
        return _auto_spec(shape, fsdp_size, min_size)

    return jax.tree_util.tree_map_with_path(spec, tree)


def shardings(tree: Any, mesh: Mesh, rules: Sequence[tuple[str, P]] = DEFAULT_RULES,
              min_size: int = MIN_FSDP_SIZE) -> Any:
    return jax.tree_util.tree_map(lambda s: NamedSharding(mesh, s),
                                  param_specs(tree, mesh, rules, min_size),
                                  is_leaf=lambda x: isinstance(x, P))


def batch_sharding(mesh: Mesh, ndim: int = 1) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXES, *([None] * (ndim - 1))))


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Place a host batch (global arrays, leading batch axis) on the mesh.

    On several hosts each process passes its local slice and the global array is assembled."""
    n = mesh.shape["data"] * mesh.shape["fsdp"]

    def put(x):
        x = np.asarray(x) if not isinstance(x, jax.Array) else x
        if x.ndim == 0:
            return jax.device_put(x, NamedSharding(mesh, P()))
        if jax.process_count() == 1 and x.shape[0] % n != 0:
            raise ValueError(f"batch size {x.shape[0]} is not divisible by the {n} devices of the mesh")
        s = batch_sharding(mesh, x.ndim)
        if jax.process_count() > 1:
            return jax.make_array_from_process_local_data(s, x)
        return jax.device_put(x, s)

    return jax.tree_util.tree_map(put, batch)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())
