"""Shared by the serving questions' GPU scripts (benchmarks/quant_gpu_*.py, run by
benchmarks/gpu_call_serving.sh): the record written after every row, one policy compile + timing
with the HLO counts, the outputs on the parity observation, and parity against saved references.

Everything that times or compiles comes from benchmarks/policy_latency.py (one definition of the
timed function: forward + heads + unnormalize + AdaHorizon, weights as a flat list of arrays).
Importing this module does not start the JAX backend (the scripts set XLA env first).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PARITY_RNG = 100  # policy_latency.py's observation sets at batch 1: fake_obs(1, rng=100 + i), parity on i=0


class Record:
    """A JSON record {benchmark, device, jax, command, date, env, rows, ...} rewritten atomically
    after every add(), so that a killed process keeps what it measured."""

    def __init__(self, path: str, benchmark: str, argv=None, **extra):
        import jax

        d = jax.devices()[0]
        self.path = path
        self.rec = dict(benchmark=benchmark, device=getattr(d, "device_kind", d.platform), jax=jax.__version__,
                        host=platform.node(),
                        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                        command=f"python benchmarks/{benchmark}.py " + " ".join(sys.argv[1:] if argv is None else argv),
                        xla_flags=os.environ.get("XLA_FLAGS", ""),
                        xla_mem_fraction=os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION"),
                        xla_preallocate=os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE"), rows=[], **extra)
        self.flush()

    def add(self, row: dict, log=print) -> dict:
        self.rec["rows"].append(row)
        log({k: v for k, v in row.items() if k not in ("hlo_pads", "top")})
        self.flush()
        return row

    def set(self, **kw):
        self.rec.update(kw)
        self.flush()

    def flush(self):
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(self.rec, f, indent=1, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x))
        os.replace(tmp, self.path)


def obs_sets(cfg, batch: int = 1):
    return [cfg.fake_obs(batch, rng=PARITY_RNG * batch + i) for i in range(3)]


def compile_and_time(graphdef, cfg, leaves, treedef, obs_list, *, iters=50, warmup=5, options=None,
                     base_cfg=None):
    """(compiled, row): policy_latency's timed function compiled (with XLA `options`), its HLO
    counts and memory, median / p90 / dispatch over `iters` calls with the observations rotated."""
    import jax.numpy as jnp

    from benchmarks import policy_latency as pl
    from evla_jax.actions import adahorizon as ah

    q01, q99 = (jnp.asarray(x) for x in pl._stats(base_cfg or cfg))
    policy = pl.make_policy(graphdef, cfg, treedef, q01, q99)
    ada = ah.AdaHorizonState.zeros((obs_list[0].tokens.shape[0],))
    t = time.perf_counter()
    compiled = policy.lower(leaves, obs_list[0], ada).compile(compiler_options=options or None)
    compile_s = time.perf_counter() - t
    text = compiled.as_text() or ""
    hlo = {k: text.count(m) for k, m in pl.HLO_MARKERS.items()}
    args = [(leaves, o, ada) for o in obs_list]
    med, p90, disp, n = pl.time_calls(compiled, args, iters, warmup)
    row = dict(median_ms=med * 1e3, p90_ms=p90 * 1e3, dispatch_ms=disp * 1e3, runs=n, compile_s=compile_s,
               hlo=hlo, **pl._xla_memory(compiled), peak_gib=pl._mem() / 2**30)
    return compiled, row, args, text


def outputs(compiled, args) -> dict:
    out = compiled(*args)
    return dict(bin_logits=np.asarray(out[3], np.float32), cont_actions=np.asarray(out[4], np.float32),
                disc_ids=np.asarray(out[5], np.int64))


def load_refs(path: str | None) -> tuple[dict, dict, np.ndarray | None]:
    """({reference: outputs}, obs arrays, fingerprint) from latency_torch.save_refs (or empty)."""
    if not path or not os.path.isfile(path):
        return {}, {}, None
    z = np.load(path)
    refs, obs = {}, {}
    for k in z.files:
        if k.startswith("obs/"):
            obs[k[4:]] = np.array(z[k])
        elif "/" in k:
            r, name = k.split("/", 1)
            refs.setdefault(r, {})[name] = np.array(z[k])
    return refs, obs, (np.array(z["fingerprint"]) if "fingerprint" in z.files else None)


def parity(ours: dict, refs: dict) -> dict:
    """{reference: {kl_bins_mean, kl_bins_max, cont_rel, ids_equal}} (latency_torch.py's metrics)."""
    from benchmarks.common import kl, rel

    out = {}
    for name, ref in refs.items():
        k = kl(ref["bin_logits"], ours["bin_logits"])
        out[name] = dict(kl_bins_mean=k[0], kl_bins_max=k[1], cont_rel=rel(ours["cont_actions"], ref["cont_actions"]),
                         ids_equal=float((ours["disc_ids"] == ref["disc_ids"]).mean()))
    return out


def same_obs(obs, saved: dict) -> bool:
    return bool(saved) and all(np.array_equal(np.asarray(getattr(obs, k)), v) for k, v in saved.items())


def log(*x):
    print(*x, flush=True)
