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
