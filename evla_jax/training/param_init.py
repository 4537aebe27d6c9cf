"""Sharded random init of the model, one small cached program per distinct parameter draw.

A jitted `cfg.create(key)` of the 7B model is one XLA program with ~1,100 random-number kernels
(the ViT blocks are not stacked), and it takes minutes to compile on a GPU. But every parameter
value is the result of exactly one `ParamInit` call (normal / uniform / full, with the key counter
at that moment). So the abstract trace records, for every leaf, the call that made it; each call is
then replayed in a jitted program whose `out_shardings` is that leaf's sharding. The values are
those of the jitted `cfg.create(key)` (the same ops on the same keys), every array is written
straight into its shards (nothing is materialised unsharded), and programs are cached per
(call, shape, dtype, sharding): about 60 compiles at 7B, each a fraction of a second.

A leaf whose value did not come straight from a `ParamInit` call (none today) falls back to one
jitted `cfg.create` that returns only those leaves (XLA drops the rest of the program).
This file knows the model only through `cfg.create` and `ParamInit`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from evla_jax.models.layers import ParamInit


@dataclasses.dataclass(frozen=True)
class Draw:
    """One recorded `ParamInit` call: method(shape, arg, dtype) with the key counter at `count`."""

    method: str  # "normal" | "uniform" | "full"
    shape: tuple
    arg: float  # std | bound | value
    dtype: str
    count: int


class _Recorder(ParamInit):
    """A traced ParamInit that remembers which call produced which array (by object identity)."""

    def __init__(self, rng):
        super().__init__(rng)
        if self.np_rng is not None:
            raise ValueError("record the init under a trace (nnx.eval_shape), not eagerly")
        self.draws: dict[int, Draw] = {}

    def _record(self, method, shape, arg, dtype):
        count = self.count
        value = getattr(ParamInit, method)(self, shape, arg, dtype)
        self.draws[id(value)] = Draw(method, tuple(int(s) for s in shape), float(arg),
                                     jnp.dtype(dtype).name, int(count))
        return value

    def normal(self, shape, std, dtype):
        return self._record("normal", shape, std, dtype)

    def uniform(self, shape, bound, dtype):
        return self._record("uniform", shape, bound, dtype)

    def full(self, shape, value, dtype):
        return self._record("full", shape, value, dtype)


def abstract_split(mcfg, rng, trainable_filter):
    """(graphdef, trainable, frozen, draws): abstract states (ShapeDtypeStruct leaves) and, per
    state, the list of `Draw`s (or None) in `jax.tree_util.tree_leaves` order."""
    draws = {}

    def create():
        rec = _Recorder(rng)
        model = mcfg.create(rec)
        _, trainable, frozen = nnx.split(model, trainable_filter, ...)
        draws["trainable"] = [rec.draws.get(id(x)) for x in jax.tree_util.tree_leaves(trainable)]
        draws["frozen"] = [rec.draws.get(id(x)) for x in jax.tree_util.tree_leaves(frozen)]
        return model

    abstract = nnx.eval_shape(create)
    graphdef, trainable, frozen = nnx.split(abstract, trainable_filter, ...)
    return graphdef, trainable, frozen, (draws["trainable"], draws["frozen"])


@functools.lru_cache(maxsize=None)
def _drawer(method: str, shape: tuple, arg: float, dtype: str, sharding):
    def draw(key, count):
        init = ParamInit(key)  # traced: the jax.random path, as under the jitted cfg.create
        init.count = count
        return getattr(init, method)(shape, arg, jnp.dtype(dtype))

    return jax.jit(draw, out_shardings=sharding)


def materialize(mcfg, rng, trainable_filter, abstract_states, draws, shardings) -> list:
    """Concrete, sharded (trainable, frozen) for `abstract_states` = the (trainable, frozen) of
    `abstract_split`, given their per-leaf `draws` and `shardings` (same structure as the states)."""
    key = np.asarray(jax.random.key_data(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key)
                     else rng)
    flat = [jax.tree_util.tree_flatten(s) for s in abstract_states]
    sh = [jax.tree_util.tree_leaves(s) for s in shardings]
    out = []
    missing = []  # (state index, leaf index)
    for i, ds in enumerate(draws):
        vals = []
        for j, d in enumerate(ds):
            if d is None:
                missing.append((i, j))
                vals.append(None)
                continue
            fn = _drawer(d.method, d.shape, d.arg, d.dtype, sh[i][j])
            vals.append(fn(key, np.int32(d.count)))
        out.append(vals)
    if missing:
        for (i, j), v in zip(missing, _jitted_leaves(mcfg, rng, trainable_filter, missing, sh)):
            out[i][j] = v
    return [jax.tree_util.tree_unflatten(treedef, vals) for (_, treedef), vals in zip(flat, out)]


def _jitted_leaves(mcfg, rng, trainable_filter, which, shardings) -> list[Any]:
    def create():
        _, trainable, frozen = nnx.split(mcfg.create(rng), trainable_filter, ...)
        states = [jax.tree_util.tree_leaves(trainable), jax.tree_util.tree_leaves(frozen)]
        return [states[i][j] for i, j in which]

    return jax.jit(create, out_shardings=[shardings[i][j] for i, j in which])()

