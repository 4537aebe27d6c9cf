"""Per-task AdaHorizon thresholds from the MAD of successful episodes (an option, offline).

Collect the per-step MAD of every chunk queried in an episode (EnsembleOutput.mad rows where the
env queried), then `add_episode(task, mads, success)`. Only successful episodes count. For each
task with at least `min_episodes` successes:

  threshold        = percentile(all their mads, threshold_pct)   (default 75th)
  replan_threshold = percentile(all their mads, replan_pct)      (default 90th)

(linear interpolation, NumPy's default percentile). Tasks without enough successes keep the
defaults (AdaHorizonConfig: 0.03 / 0.06). `per_env(tasks)` gives "B" arrays for
ensemblers.with_thresholds. Plain NumPy: this is bookkeeping between evaluation runs and must not
run inside a jitted step. Saved as JSON, written atomically.

The units are those of the MADs added: an ensembler's EnsembleOutput.mad is what its thresholds
are compared with (raw mean |cont - disc| for the paper's adahorizon; the normalized pose MAD for
variants.adahorizon_norm), so calibrating a variant means feeding it the MADs logged while that
variant ran. `calibrated_config` puts a pick into an ensembler config {"name", **options};
`save_ensembler_config` / `load_ensembler_config` store that config (with where its thresholds
came from) as the file export.py's --ensembler-config takes, so the deployed policy uses them.
"""

from __future__ import annotations

import json
from collections.abc import Hashable, Sequence

import numpy as np

from evla_jax.actions.adahorizon import AdaHorizonConfig

_DEFAULT = AdaHorizonConfig()


class Calibrator:
    def __init__(
        self,
        threshold_pct: float = 75.0,
        replan_pct: float = 90.0,
        min_episodes: int = 1,
        default: AdaHorizonConfig = _DEFAULT,
    ):
        for name, p in (("threshold_pct", threshold_pct), ("replan_pct", replan_pct)):
            if not 0.0 <= float(p) <= 100.0:
                raise ValueError(f"Calibrator {name}={p!r} must be a percentile in [0, 100]")
        if int(min_episodes) < 1:
            raise ValueError(f"Calibrator min_episodes={min_episodes!r} must be >= 1")
        self.threshold_pct = float(threshold_pct)
        self.replan_pct = float(replan_pct)
        self.min_episodes = int(min_episodes)
        self.default = (float(default.threshold), float(default.replan_threshold))
        self._mads: dict = {}  # task -> list of 1-D float64 arrays (successful episodes)

    def add_episode(self, task: Hashable, mads, success: bool) -> None:
        """mads: any-shape array of one episode's per-step MADs (e.g. "N K" for N queries)."""
        mads = np.asarray(mads, np.float64).reshape(-1)
        if mads.size == 0:
            raise ValueError(f"task {task!r}: an episode with no MAD values (did it never query?)")
        if not np.all(np.isfinite(mads)):
            raise ValueError(f"task {task!r}: MADs contain NaN/inf; check the model outputs")
        if success:
            self._mads.setdefault(task, []).append(mads)

    def n_episodes(self, task: Hashable) -> int:
        return len(self._mads.get(task, []))

    def thresholds(self) -> dict:
        """{task: (threshold, replan_threshold)} for every task with enough successes."""
        out = {}
        for task, eps in self._mads.items():
            if len(eps) >= self.min_episodes:
                allm = np.concatenate(eps)
                out[task] = (
                    float(np.percentile(allm, self.threshold_pct)),
                    float(np.percentile(allm, self.replan_pct)),
                )
        return out

    def per_env(self, tasks: Sequence[Hashable]):
        """(threshold "B", replan_threshold "B") float32 for each env's task (defaults if unknown)."""
        table = self.thresholds()
        pairs = [table.get(t, self.default) for t in tasks]
        arr = np.asarray(pairs, np.float32).reshape(len(pairs), 2)
        return arr[:, 0], arr[:, 1]

    def save(self, path: str) -> None:
        """Write the calibrated table as JSON (atomically). Task keys are stored as strings."""
        doc = {
            "threshold_pct": self.threshold_pct,
            "replan_pct": self.replan_pct,
            "min_episodes": self.min_episodes,
            "default": list(self.default),
            "tasks": {
                str(t): {"threshold": a, "replan_threshold": b, "episodes": self.n_episodes(t)}
                for t, (a, b) in self.thresholds().items()
            },
        }
        _write_json(path, doc)


def _write_json(path: str, doc: dict) -> None:
    from evla_jax import atomic

    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=2)

    atomic.write_file(path, write)


def calibrated_config(config: dict, pick) -> dict:
    """An ensembler config {"name", **options} with the Calibrator's (threshold, replan_threshold)
    (rounded to 4 significant digits, as the tables print them) in place of its own."""
    if pick is None:
        raise ValueError(f"no calibrated thresholds for {config.get('name')!r}: no calibration episode succeeded "
                         f"(run more validation episodes, or keep the defaults)")
    t, r = (float(f"{float(x):.4g}") for x in pick)
    return dict(config, threshold=t, replan_threshold=r)


def save_ensembler_config(path: str, config: dict, provenance: dict | None = None) -> None:
    """Write {"ensembler": config, "calibration": provenance} atomically (JSON)."""
    if "name" not in config:
        raise ValueError(f"ensembler config {config} has no 'name'")
    doc = {"ensembler": {k: (list(v) if isinstance(v, tuple) else v) for k, v in config.items()},
           "calibration": provenance or {}}
    _write_json(path, doc)


def load_ensembler_config(path: str) -> dict:
    """The {"name", **options} written by save_ensembler_config."""
    with open(path) as f:
        doc = json.load(f)
    cfg = doc.get("ensembler") if isinstance(doc, dict) else None
    if not isinstance(cfg, dict) or "name" not in cfg:
        raise ValueError(f"{path} holds no ensembler config (an 'ensembler' object with a 'name'); write it with "
                         f"calibrate.save_ensembler_config")
    return cfg


def load_thresholds(path: str) -> dict:
    """{task (str): (threshold, replan_threshold)} from a file written by Calibrator.save."""
    with open(path) as f:
        doc = json.load(f)
    try:
        return {
            t: (float(v["threshold"]), float(v["replan_threshold"]))
            for t, v in doc["tasks"].items()
        }
    except (KeyError, TypeError) as e:
        raise ValueError(
            f"{path} is not a Calibrator file (missing {e}); write it with Calibrator.save"
        ) from e
