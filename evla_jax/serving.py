"""Which serving layout a policy is exported and evaluated in: the rule, and the measured table it reads.

    layout, why = choose_serving_layout("7b")      # "auto": export.py's and the evaluator's default

The rule (SERVING_RULE below, recorded in every export's manifest):
  1. read the measured table: an explicit path (export --serving-table, the evaluator's
     serving_table), else $EVLA_SERVING_TABLE, else the table shipped with this package
     (evla_jax/serving_layouts.json, package data: PACKAGED_TABLE). A benchmark never changes what
     is served: benchmarks/serving_table.py writes its --out, and only `--install` (a deliberate,
     reviewed step) replaces the packaged table. The table holds one GPU call's join of our latency
     of each layout and its parity against PyTorch bf16 on the same weights;
  2. take its rows for this model size (ModelConfig.name), at batch 1;
  3. keep those that meet the accuracy bar against PyTorch bf16 (ACCURACY_BAR: KL over the 256 bins
     <= 1e-3 nats at its max over slots, every discrete id equal, continuous relative error <= 3e-2),
     recomputed here from the metrics (a row's own verdict is not trusted);
  4. of those, pick the layout of the fastest row (median ms);
  5. no table, no rows for this size, or none meeting the bar: "fused" (bf16, the same function as the
     trained model: models/inference.py).
The rule only reads numbers that were measured; it never assumes a layout is faster.
Command buffers are a runtime setting, not a layout: a row measured without them says so
(`command_buffers: false`), and `why` carries the XLA flag that reproduces it.
This file knows nothing of models or training; it reads one JSON file.
"""

from __future__ import annotations

import json
import os

DEFAULT_LAYOUT = "fused"
EXPORTABLE = ("fused", "int8", "int8g", "int4", "fp8", "as_trained")
PACKAGED_TABLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "serving_layouts.json")
ACCURACY_BAR = {"kl_bins_max": 1e-3, "ids_equal": 1.0, "cont_rel": 3e-2}
TABLE_ENV = "EVLA_SERVING_TABLE"
NO_COMMAND_BUFFERS_FLAG = "--xla_gpu_enable_command_buffer="
SERVING_RULE = ("fastest layout (median ms, batch 1) of the measured table's rows for this model size "
                "that meet the accuracy bar vs PyTorch bf16 (KL bins max <= 1e-3, ids all equal, "
                "cont rel <= 3e-2); else 'fused'")


def default_table_path() -> str:
    """$EVLA_SERVING_TABLE, else the packaged table (never a benchmark's output folder)."""
    return os.environ.get(TABLE_ENV) or PACKAGED_TABLE


def meets_bar(row: dict, bar: dict = ACCURACY_BAR) -> bool:
    """Does one table row's accuracy (against PyTorch bf16) meet the bar? Missing metrics: no."""
    try:
        return (float(row["kl_bins_max"]) <= bar["kl_bins_max"] and float(row["ids_equal"]) >= bar["ids_equal"]
                and float(row["cont_rel"]) <= bar["cont_rel"])
    except (KeyError, TypeError, ValueError):
        return False


def read_table(path: str | None = None) -> dict:
    """{size: {"rows": [...], "device": ..., ...}} or {} when there is no table."""
    path = path or default_table_path()
    if not os.path.isfile(path):
        return {}
    with open(path, encoding="utf-8") as f:
        table = json.load(f)
    if not isinstance(table, dict):
        raise ValueError(f"{path}: the serving table is a JSON {type(table).__name__}, not an object "
                         f"{{size: {{rows: [...]}}}}; rewrite it with benchmarks/serving_table.py")
    return table


def choose_serving_layout(size: str, table_path: str | None = None) -> tuple[str, dict]:
    """(layout, why): the rule above for a model of `size` (ModelConfig.name)."""
    path = table_path or default_table_path()
    entry = read_table(path).get(size)
    why = {"rule": SERVING_RULE, "table": path if entry else None}
    if not entry:
        return DEFAULT_LAYOUT, dict(why, reason=f"no measured table for size {size!r}")
    rows = [r for r in entry.get("rows", []) if r.get("batch", 1) == 1 and r.get("layout") in EXPORTABLE
            and isinstance(r.get("median_ms"), (int, float))]
    ok = [r for r in rows if meets_bar(r)]
    if not ok:
        return DEFAULT_LAYOUT, dict(why, reason=f"none of {len(rows)} measured rows meets the accuracy bar")
    best = min(ok, key=lambda r: r["median_ms"])
    why.update(reason="fastest measured layout within the accuracy bar", variant=best.get("variant"),
               median_ms=best["median_ms"], device=entry.get("device"), date=entry.get("date"),
               command_buffers=best.get("command_buffers", True))
    if best.get("command_buffers") is False:
        why["xla_flags"] = NO_COMMAND_BUFFERS_FLAG
    return best["layout"], why


def check_layout(layout: str) -> str:
    if layout != "auto" and layout not in EXPORTABLE:
        raise ValueError(f"serving layout {layout!r}; use 'auto' or one of {EXPORTABLE}")
    return layout


def resolve(layout: str, size: str, table_path: str | None = None) -> tuple[str, dict]:
    """`layout` itself, or the rule's choice for "auto"."""
    if check_layout(layout) == "auto":
        return choose_serving_layout(size, table_path)
    return layout, {"rule": "chosen by the caller"}
