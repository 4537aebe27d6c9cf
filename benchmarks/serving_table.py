"""The measured serving-layout table that export.py's "auto" reads (evla_jax/serving.py's rule).

    python benchmarks/serving_table.py --latency=$OUT/latency_jax.json --parity=$OUT/latency_torch.json \
        [--direct=$OUT/direct_fused.json,$OUT/direct_int8.json] --out=$OUT/serving_layouts.json \
        [--merge-into=evla_jax/serving_layouts.json] [--against=torch_bf16] [--install]

Joins, per JAX variant at batch 1: our latency row (policy_latency.py) and its parity row against
the PyTorch reference (`--against`, torch bf16 on the GPU) into one row {layout, variant, median_ms,
command_buffers, weights_gib, kl_bins_max, ids_equal, cont_rel, meets_bar, ...}. Rows of --direct
runs (each layout drawn directly under a memory cap) give each layout's own serving peak
("memory"). Prints the table as markdown (for RESULTS.md) and writes {size: table} to --out,
keeping the other sizes of --merge-into. A variant without a parity row has no accuracy and can
never be chosen. A latency row may carry its own parity (`parity` = {against: metrics}, written by
benchmarks/quant_gpu_layouts.py): it is used when no --parity record has that variant.
What export / eval serve is the packaged table (evla_jax/serving.py PACKAGED_TABLE): this script
writes it only with --install (the table is then --merge-into'd with the packaged one, so other
sizes are kept); --out alone never changes what is served. Nothing here measures anything: it only
joins the records it is given.
"""

from __future__ import annotations

import argparse
import json
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from evla_jax import serving  # noqa: E402


def _load(paths: str) -> list[dict]:
    return [json.load(open(p)) for p in paths.split(",") if p and os.path.isfile(p)]


def build_table(latency: list[dict], parity: list[dict], direct: list[dict], against: str) -> dict:
    if not latency:
        raise ValueError("no latency record: pass --latency=policy_latency.py's JSON")
    rec = latency[0]
    acc = {}
    for r in (row for p in parity for row in p["rows"]):
        if r.get("impl", "").startswith("parity:") and r.get("against") == against:
            acc[r["impl"].split(":", 1)[1]] = r
    rows = []
    for r in (row for rec_ in latency for row in rec_["rows"]):
        if "error" in r or r.get("batch") != 1 or r.get("layout") not in serving.EXPORTABLE:
            continue
        a = acc.get(r["variant"]) or (r.get("parity") or {}).get(against, {})
        row = dict(layout=r["layout"], variant=r["variant"], impl=r["impl"], batch=1, median_ms=r["median_ms"],
                   p90_ms=r["p90_ms"], dispatch_ms=r.get("dispatch_ms"), command_buffers=r.get("command_buffers", True),
                   hlo_command_buffers=(r.get("hlo") or {}).get("command_buffer"),
                   weights_gib=r.get("weights_gib"), xla_peak_gib=r.get("xla_peak_gib"),
                   against=against if a else None,
                   **{k: a.get(k) for k in ("kl_bins_mean", "kl_bins_max", "cont_rel", "ids_equal")})
        row["meets_bar"] = serving.meets_bar(row)
        rows.append(row)
    memory = [dict(layout=r.get("layout"), variant=r.get("variant"), peak_gib=r.get("peak_gib"),
                   weights_gib=r.get("weights_gib"), xla_peak_gib=r.get("xla_peak_gib"), median_ms=r.get("median_ms"),
                   xla_mem_fraction=d.get("xla_mem_fraction"), device=d.get("device"))
              for d in direct for r in d["rows"] if "error" not in r and r.get("batch") == 1]
    return dict(size=rec["size"], device=rec.get("device"), date=rec.get("date"), jax=rec.get("jax"),
                against=against, bar=serving.ACCURACY_BAR, rule=serving.SERVING_RULE,
                commands=[x.get("command") for x in latency + parity + direct], rows=rows, memory=memory)


def markdown(t: dict) -> str:
    out = [f"| variant | median ms | p90 ms | dispatch ms | weights GiB | KL bins max | cont rel | ids equal | meets bar |",
           "|---|---|---|---|---|---|---|---|---|"]
    f = lambda x, spec: "" if x is None else format(x, spec)  # noqa: E731
    for r in sorted(t["rows"], key=lambda r: r["median_ms"]):
        out.append(f"| `{r['variant']}` | {r['median_ms']:.2f} | {r['p90_ms']:.2f} | {f(r['dispatch_ms'], '.2f')} | "
                   f"{f(r['weights_gib'], '.2f')} | {f(r['kl_bins_max'], '.1e')} | {f(r['cont_rel'], '.1e')} | "
                   f"{f(r['ids_equal'], '.3f')} | {'yes' if r['meets_bar'] else 'no'} |")
    if t["memory"]:
        out += ["", "| direct layout | peak GiB (process) | weights GiB | XLA peak GiB | median ms |", "|---|---|---|---|---|"]
        for m in t["memory"]:
            out.append(f"| `{m['variant']}` | {f(m['peak_gib'], '.2f')} | {f(m['weights_gib'], '.2f')} | "
                       f"{f(m['xla_peak_gib'], '.2f')} | {f(m['median_ms'], '.2f')} |")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--latency", required=True, help="policy_latency.py JSON(s) of the JAX variants, comma list")
    p.add_argument("--parity", default="", help="policy_latency.py --torch-from JSON(s) with the parity rows")
    p.add_argument("--direct", default="", help="JSON(s) of --direct runs (serving peak per layout)")
    p.add_argument("--against", default="torch_bf16", help="which reference the bar is checked against")
    p.add_argument("--out", default=None, help="where the table is written (required unless --install)")
    p.add_argument("--merge-into", default=None, help="an existing table whose other sizes are kept")
    p.add_argument("--install", action="store_true",
                   help=f"ALSO replace the packaged table {serving.PACKAGED_TABLE} (what export/eval serve)")
    a = p.parse_args(argv)
    if not a.out and not a.install:
        p.error("give --out (a table file) and/or --install (the packaged table)")
    table = build_table(_load(a.latency), _load(a.parity), _load(a.direct), a.against)
    targets = ([(a.out, a.merge_into)] if a.out else []) + \
        ([(serving.PACKAGED_TABLE, serving.PACKAGED_TABLE)] if a.install else [])
    for out, merge_into in targets:
        merged = serving.read_table(merge_into) if merge_into else {}
        merged[table["size"]] = table
        tmp = out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(merged, f, indent=1)
        os.replace(tmp, out)
        print(f"wrote {out}")
    print(markdown(table))
    choice, why = serving.choose_serving_layout(table["size"], targets[0][0])
    print(f"\nexport --serving-layout=auto picks {choice!r} for size {table['size']!r}: {why.get('reason')}"
          + (f" ({why.get('variant')}, {why.get('median_ms'):.2f} ms)" if why.get("variant") else ""))
    return table


if __name__ == "__main__":
    main()
