"""Table IV cells by name with options, for benchmarks/evidence.py (issue 40): parse
"name:key=value" specs, fill the dataset statistics of the variants that judge the heads in
normalized units, and turn `threshold=calibrated` into thresholds the Calibrator fits on
VALIDATION episodes of that very ensembler (its own MADs, its own units), stored as the file
export.py's --ensembler-config reads (JSON) so the deployed policy uses the same ones.

  cont,act_temporal,adahorizon,adahorizon_norm,adahorizon_norm:source=cont,
  adahorizon_norm:threshold=calibrated,act_temporal:source=disc,act_decay,cogact_norm

No rollouts here; evidence.py runs the stages.
"""

from __future__ import annotations

import json
import os

CALIBRATED = "calibrated"


def parse(text: str) -> list[dict]:
    """Comma-separated specs -> [{"name", **options}] (names checked against the registry)."""
    from evla_jax.actions import registry

    out = [registry.parse_spec(x) for x in text.split(",") if x.strip()]
    labels = [json.dumps(s, sort_keys=True) for s in out]
    if len(set(labels)) != len(labels):
        raise SystemExit(f"--ensemblers {text!r} names a cell twice")
    return out


def needs_stats(specs) -> bool:
    from evla_jax.actions.names import NEEDS_STATS

    return any(s["name"] in NEEDS_STATS for s in specs)


def is_calibrated(spec: dict) -> bool:
    return spec.get("threshold") == CALIBRATED


def resolve(spec: dict, stats) -> dict:
    """The spec with q01 / q99 filled where its ensembler needs them (stats = (q01, q99) or None)."""
    from evla_jax.actions import registry

    opts = {k: v for k, v in spec.items() if k != "name"}
    cal = is_calibrated(spec)
    if cal:
        opts.pop("threshold")
    if cal and "replan_threshold" in opts:
        raise SystemExit(f"{spec}: threshold=calibrated fits both thresholds; drop replan_threshold")
    q01, q99 = stats if stats is not None else (None, None)
    try:
        opts = registry.resolve_options(spec["name"], opts, q01, q99)
    except ValueError as e:
        raise SystemExit(f"{spec['name']}: {e} (--policy zero / expert carry no statistics: use "
                         f"--checkpoint)") from None
    return {"name": spec["name"], **opts, **({"threshold": CALIBRATED} if cal else {})}


def calibration_spec(spec: dict) -> dict:
    """What the calibration batches run: the ensembler at its default thresholds."""
    return {k: v for k, v in spec.items() if k not in ("threshold", "replan_threshold")}


def short(spec: dict) -> str:
    """A file-name-safe tag of a spec without its statistics."""
    keep = {k: v for k, v in sorted(spec.items()) if k not in ("name", "q01", "q99")}
    tag = spec["name"] + "".join(f"_{k}-{v}" for k, v in keep.items())
    return "".join(c if c.isalnum() or c in "._-" else "-" for c in tag)


def save(out_dir: str, spec: dict, provenance: dict) -> str:
    """OUT/ensembler_<tag>.json (calibrate.save_ensembler_config); returns its path."""
    from evla_jax.actions import calibrate

    path = os.path.join(out_dir, f"ensembler_{short(spec)}.json")
    calibrate.save_ensembler_config(path, spec, provenance)
    return path


def export_command(run: str | None, spec: dict) -> str:
    """The export line that deploys this ensembler (statistics are filled from the checkpoint)."""
    opts = {k: v for k, v in spec.items() if k not in ("name", "q01", "q99")}
    return (f"python -m evla_jax.export --checkpoint={run or 'RUN_DIR'} --out=exports/{short(spec)} "
            f"--ensembler={spec['name']} --ensembler-config='{json.dumps(opts, sort_keys=True)}'")
