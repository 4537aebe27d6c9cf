"""The export rule (evla_jax/serving.py) on hand-made tables: the fastest measured layout within
the accuracy bar for this size, else "fused"; a row's own verdict is not trusted; no table, another
size, or a bad layout name behave as documented."""

import json

import pytest

from evla_jax import serving


def _row(layout, ms, kl=1e-4, ids=1.0, cont=1e-2, **kw):
    return dict(layout=layout, variant=kw.pop("variant", layout), batch=1, median_ms=ms, kl_bins_max=kl,
                ids_equal=ids, cont_rel=cont, **kw)


def _table(tmp_path, rows, size="7b"):
    path = tmp_path / "serving_layouts.json"
    path.write_text(json.dumps({size: {"device": "NVIDIA H100 80GB HBM3", "date": "d", "rows": rows}}))
    return str(path)


def test_the_fastest_layout_within_the_bar_wins(tmp_path):
    rows = [_row("fused", 15.7), _row("int8", 14.0, cont=2.9e-2),
            _row("fp8", 9.0, kl=5.7e-3, cont=0.14, meets_bar=True),  # its own verdict is ignored
            _row("int4", 8.0, ids=55 / 56),  # one discrete id differs: out
            _row("int8", 13.0, variant="int8-nocb", command_buffers=False)]
    layout, why = serving.choose_serving_layout("7b", _table(tmp_path, rows))
    assert layout == "int8" and why["variant"] == "int8-nocb" and why["median_ms"] == 13.0
    assert why["xla_flags"] == serving.NO_COMMAND_BUFFERS_FLAG and why["device"].startswith("NVIDIA")


@pytest.mark.parametrize("bad", [dict(kl=1.1e-3), dict(cont=3.1e-2), dict(ids=0.99), dict(kl=None)])
def test_each_bar_excludes_a_row(tmp_path, bad):
    rows = [_row("fused", 15.7), _row("int8", 9.0, **bad)]
    assert serving.choose_serving_layout("7b", _table(tmp_path, rows))[0] == "fused"
    assert serving.meets_bar(_row("int8", 9.0)) and not serving.meets_bar(_row("int8", 9.0, **bad))


def test_no_table_other_size_or_no_row_within_the_bar_give_fused(tmp_path):
    assert serving.choose_serving_layout("7b", str(tmp_path / "missing.json")) == (
        "fused", {"rule": serving.SERVING_RULE, "table": None, "reason": "no measured table for size '7b'"})
    path = _table(tmp_path, [_row("int8", 1.0)], size="small")
    assert serving.choose_serving_layout("7b", path)[0] == "fused"
    assert serving.choose_serving_layout("small", path)[0] == "int8"
    path = _table(tmp_path, [_row("int8", 1.0, kl=1.0), _row("scan", 0.5)])  # not an exportable layout
    layout, why = serving.choose_serving_layout("7b", path)
    assert layout == "fused" and "none of 1" in why["reason"]


def test_resolve_checks_names_and_reads_the_env_table(tmp_path, monkeypatch):
    assert serving.resolve("int4", "7b")[0] == "int4"
    with pytest.raises(ValueError, match="serving layout 'int3'"):
        serving.resolve("int3", "7b")
    monkeypatch.setenv(serving.TABLE_ENV, _table(tmp_path, [_row("int8", 1.0)]))
    assert serving.default_table_path().endswith("serving_layouts.json")
    assert serving.resolve("auto", "7b")[0] == "int8"
    (tmp_path / "serving_layouts.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not an object"):
        serving.resolve("auto", "7b")


# ---------------------------------------------------------------- the packaged table (issue 43)
def test_the_default_table_is_package_data_not_a_benchmark_output(monkeypatch):
    import os

    monkeypatch.delenv(serving.TABLE_ENV, raising=False)
    path = serving.default_table_path()
    assert path == serving.PACKAGED_TABLE and os.path.isfile(path)
    assert os.path.dirname(path) == os.path.dirname(os.path.abspath(serving.__file__))
    assert "benchmarks" not in os.path.relpath(path, os.path.dirname(serving.__file__))
    table = serving.read_table()
    rows = table["7b"]["rows"]
    for r in rows:  # a stored verdict equals the rule's own, and every row names its card and command
        assert r["meets_bar"] == serving.meets_bar(r), r
    assert table["7b"]["device"].startswith("NVIDIA") and table["7b"]["commands"]
    layout, why = serving.choose_serving_layout("7b")
    fastest_ok = min((r for r in rows if serving.meets_bar(r) and r["layout"] in serving.EXPORTABLE),
                     key=lambda r: r["median_ms"])
    assert layout == fastest_ok["layout"] and why["median_ms"] == fastest_ok["median_ms"]
    assert serving.choose_serving_layout("debug")[0] == "fused"  # no rows for debug


def test_a_benchmark_table_changes_nothing_served_unless_installed(tmp_path, monkeypatch):
    from benchmarks import serving_table

    monkeypatch.delenv(serving.TABLE_ENV, raising=False)
    before = open(serving.PACKAGED_TABLE, "rb").read()
    lat = dict(size="7b", device="NVIDIA H100 80GB HBM3", date="d", command="c",
               rows=[dict(impl="jax:int8g", variant="int8g", layout="int8g", batch=1, median_ms=1.0, p90_ms=1.1,
                          parity={"torch_bf16": dict(kl_bins_max=1e-4, ids_equal=1.0, cont_rel=2e-2)})])
    (tmp_path / "lat.json").write_text(json.dumps(lat))
    serving_table.main([f"--latency={tmp_path / 'lat.json'}", f"--out={tmp_path / 'table.json'}"])
    assert open(serving.PACKAGED_TABLE, "rb").read() == before  # --out alone: what is served is unchanged
    assert serving.choose_serving_layout("7b", str(tmp_path / "table.json"))[0] == "int8g"  # the row's own parity
    fake = tmp_path / "pkg" / "serving_layouts.json"
    fake.parent.mkdir()
    fake.write_text(json.dumps({"small": {"rows": []}}))
    monkeypatch.setattr(serving, "PACKAGED_TABLE", str(fake))
    serving_table.main([f"--latency={tmp_path / 'lat.json'}", "--install"])
    assert sorted(json.loads(fake.read_text())) == ["7b", "small"]  # installed, other sizes kept
    assert serving.choose_serving_layout("7b")[0] == "int8g"
