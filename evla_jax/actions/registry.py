"""Every ensembler by name: the names, labels and Table IV's cells of names.py (the one list,
which eval.py, export.py, deploy/run_arm.py, sweep and the evidence scripts read) with their
make_ functions.

  NAMES          every registered ensembler (the paper's six first)
  PAPER_NAMES    paper Table IV's six, its order (the default cells)
  get_ensembler(name, **options)        build one (options checked against its make_ function)
  build(name, options, chunk_len=, action_dim=, q01=, q99=) -> (Ensembler, full config dict)
                 fills the dataset statistics of the variants that need them; the dict
                 {"name", **options} rebuilds the same ensembler (what a manifest stores)
  factory(chunk_len, action_dim, q01=, q99=) -> make(spec) -> (Ensembler, config dict)
                 build() bound to one model's sizes and statistics: what every caller that runs
                 a policy uses, so a chunk length other than 8 never meets the defaults
  parse_spec("adahorizon_norm:source=cont:threshold=0.1") -> {"name": ..., **options}
  label(name, options)                  a table's name for a configured ensembler

Option values are canonical: lists become tuples of floats (the configs are hashable: a
compiled program is cached on them, rollout._layout). This file builds nothing jitted itself.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Mapping

import numpy as np

from evla_jax.actions import ensemblers as E
from evla_jax.actions import names as N
from evla_jax.actions import variants as V


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str
    factory: Callable
    label: str
    paper_pct: float | None = None  # paper Table IV, LIBERO-Spatial (SPEC section 7)
    needs_stats: bool = False  # takes the dataset's q01 / q99 (build fills them)


_FACTORIES = {
    "cont": E.make_cont, "ar": E.make_ar, "adahorizon": E.make_adahorizon, "act_temporal": E.make_act_temporal,
    "cogact": E.make_cogact, "hybridvla": E.make_hybridvla, "adahorizon_norm": V.make_adahorizon_norm,
    "act_decay": V.make_act_decay, "cogact_norm": V.make_cogact_norm,
}
if set(_FACTORIES) != set(N.NAMES):
    raise ImportError(f"registry.py's factories {sorted(_FACTORIES)} do not match names.py {sorted(N.NAMES)}")
REGISTRY: dict[str, Entry] = {n: Entry(n, _FACTORIES[n], N.LABELS[n], N.PAPER_PCT.get(n), n in N.NEEDS_STATS)
                              for n in N.NAMES}
NAMES = N.NAMES
PAPER_NAMES = N.PAPER_NAMES
SIZE_KEYS = ("chunk_len", "action_dim")


def entry(name: str) -> Entry:
    if name not in REGISTRY:
        raise ValueError(f"unknown ensembler {name!r}; choose one of {', '.join(NAMES)}")
    return REGISTRY[name]


def options_of(name: str) -> list[str]:
    return [k for k in inspect.signature(entry(name).factory).parameters if k not in SIZE_KEYS]


def canonical(options: Mapping) -> dict:
    """Lists / tuples / arrays -> tuples of floats; NumPy scalars -> Python numbers."""
    out = {}
    for k, v in dict(options).items():
        if isinstance(v, (list, tuple, np.ndarray)):
            v = tuple(float(x) for x in np.asarray(v, np.float64).reshape(-1))
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def get_ensembler(name: str, **config) -> E.Ensembler:
    """Build an ensembler by name; `config` holds its keyword options (see its make_ function)."""
    factory = entry(name).factory
    allowed = set(inspect.signature(factory).parameters)
    if unknown := set(config) - allowed:
        raise ValueError(
            f"ensembler {name!r} has no option(s) {sorted(unknown)}; its options are {sorted(allowed)}"
        )
    for key in SIZE_KEYS:
        if key in config:
            E._check_int(key, config[key], 1)
    config = canonical(config)
    ens = factory(**config)
    return dataclasses.replace(ens, name=name, config=tuple(sorted(config.items())))


def ensembler_from_config(cfg: Mapping) -> E.Ensembler:
    """`cfg` = {"name": ..., **options} (a dict or an ml_collections ConfigDict)."""
    cfg = dict(cfg)
    if "name" not in cfg:
        raise ValueError(f"ensembler config {cfg} has no 'name'; one of {', '.join(NAMES)}")
    return get_ensembler(cfg.pop("name"), **cfg)


def resolve_options(name: str, options: Mapping | None = None, q01=None, q99=None) -> dict:
    """`options` with the dataset statistics filled in where the ensembler needs them and they are
    not given (an error naming the fix when they are needed and absent)."""
    opts = canonical(options or {})
    if entry(name).needs_stats and not all(k in opts for k in V.STATS_KEYS):
        if q01 is None or q99 is None:
            raise ValueError(f"ensembler {name!r} judges the heads in the model's normalized units: it needs the "
                             f"dataset's action q01 / q99 (pass q01=, q99=, e.g. the checkpoint's statistics)")
        opts.update(canonical({"q01": q01, "q99": q99}))
    return opts


def build(name: str, options: Mapping | None = None, *, chunk_len: int | None = None, action_dim: int | None = None,
          q01=None, q99=None) -> tuple[E.Ensembler, dict]:
    """(ensembler, {"name", **options}); the dict holds everything but the sizes (chunk_len,
    action_dim: the model's), so ensembler_from_config(dict, sizes) rebuilds the same one."""
    opts = {k: v for k, v in resolve_options(name, options, q01, q99).items() if k not in SIZE_KEYS}
    sizes = {k: v for k, v in (("chunk_len", chunk_len), ("action_dim", action_dim)) if v is not None}
    ens = get_ensembler(name, **sizes, **opts)
    return ens, {"name": name, **opts}


def factory(chunk_len: int, action_dim: int, q01=None, q99=None) -> Callable:
    """make(spec) -> (Ensembler, {"name", **options}) for a model of chunk length `chunk_len` and
    `action_dim` action dims (its dataset's q01 / q99 for the variants that need them). `spec`: a
    name, "name:key=value..." (parse_spec), or {"name": ..., **options}."""
    sizes = dict(chunk_len=int(chunk_len), action_dim=int(action_dim))

    def make(spec) -> tuple[E.Ensembler, dict]:
        cfg = parse_spec(spec) if isinstance(spec, str) else dict(spec)
        if "name" not in cfg:
            raise ValueError(f"ensembler config {cfg} has no 'name'; one of {', '.join(NAMES)}")
        name = cfg.pop("name")
        given = {k: cfg.pop(k) for k in SIZE_KEYS if k in cfg}
        for k, v in given.items():
            if int(v) != sizes[k]:
                raise ValueError(f"ensembler {name!r} asks for {k}={v}, but the model's is {sizes[k]}: drop "
                                 f"{k} from its options (the model's sizes are used)")
        return build(name, cfg, q01=q01, q99=q99, **sizes)

    return make


def _value(text: str):
    low = text.lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(text) if text.lstrip("-").isdigit() else float(text)
    except ValueError:
        return text


def parse_spec(spec: str) -> dict:
    """"name:key=value:key=value" -> {"name": name, key: value, ...} (numbers, none, true/false
    parsed; other values kept as strings). The name is checked; options are checked on build."""
    name, *items = spec.strip().split(":")
    entry(name)
    out = {"name": name}
    for it in items:
        k, eq, v = it.partition("=")
        if not eq or not k:
            raise ValueError(f"ensembler spec {spec!r}: option {it!r} must be key=value")
        out[k] = _value(v)
    return out


def label(name: str, options: Mapping | None = None) -> str:
    """A table's name: the registry label plus the options (statistics left out: they are the
    checkpoint's)."""
    opts = {k: v for k, v in dict(options or {}).items() if k not in V.STATS_KEYS + SIZE_KEYS}
    base = REGISTRY[name].label if name in REGISTRY else name
    return base + (" (" + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                    for k, v in sorted(opts.items())) + ")" if opts else "")
