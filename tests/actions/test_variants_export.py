"""A variant through the export manifest (issue 40): export.py builds any registered ensembler by
name, fills the normalized variants' statistics from the exported dataset's, and its manifest's
(ensembler, ensembler_config) rebuilds the same ensembler, calibrated thresholds included; the
exported step's horizons are those of the rebuilt ensembler on the exported chunks."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from evla_jax import export as E
from evla_jax.actions import registry
from evla_jax.actions.ensemblers import ChunkPrediction
from evla_jax.export_runtime import ExportedPolicy
from tests.test_export import INPUT, _stats, model  # noqa: F401  (the debug model fixture)


def test_export_builds_a_variant_by_name_with_the_exported_statistics(monkeypatch, tmp_path):
    """CI's slice of the slow test below: what export_policy hands the traced program (no compile)."""
    from evla_jax.models.config import get_model_config

    seen = {}

    def stop(graphdef, params, model_config, entry, ens, *a, **k):
        seen["ens"] = ens
        raise RuntimeError("captured")

    monkeypatch.setattr(E, "build_policy_fns", stop)
    cfg = get_model_config("debug", use_proprio=True, prompt="bare")
    with pytest.raises(RuntimeError, match="captured"):
        E.export_policy(None, None, cfg, _stats(), None, str(tmp_path / "p"), ensembler="adahorizon_norm",
                        ensembler_config={"threshold": 0.4123, "source": "cont"}, platforms=("cpu",))
    (entry,) = _stats().values()
    got = dict(seen["ens"].config)
    assert seen["ens"].name == "adahorizon_norm" and got["threshold"] == 0.4123 and got["source"] == "cont"
    np.testing.assert_array_equal(np.float32(got["q99"]), np.float32(entry["action"]["q99"]))
    with pytest.raises(ValueError, match="unknown ensembler"):
        E.export_policy(None, None, cfg, _stats(), None, str(tmp_path / "q"), ensembler="adahorizon_nrom")


@pytest.mark.slow
def test_a_calibrated_variant_round_trips_through_the_manifest(model, tmp_path):  # noqa: F811
    cfg, graphdef, state = model
    stats = _stats()
    out = str(tmp_path / "policy")
    opts = {"threshold": 0.4123, "replan_threshold": 0.9, "source": "cont", "gripper_threshold": None}
    E.export_policy(graphdef, state, cfg, stats, None, out, ensembler="adahorizon_norm", ensembler_config=opts,
                    input_image_size=INPUT, platforms=("cpu",))
    m = json.load(open(os.path.join(out, "manifest.json")))["policy"]
    assert m["ensembler"] == "adahorizon_norm"
    (entry,) = stats.values()
    # the statistics the artifact unnormalizes with (float32), and the calibrated thresholds as given
    np.testing.assert_array_equal(np.float32(m["ensembler_config"]["q01"]), np.float32(entry["action"]["q01"]))
    np.testing.assert_array_equal(np.float32(m["ensembler_config"]["q99"]), np.float32(entry["action"]["q99"]))
    assert m["ensembler_config"]["threshold"] == 0.4123 and m["ensembler_config"]["replan_threshold"] == 0.9
    assert m["ensembler_config"]["gripper_threshold"] is None
    rebuilt = registry.ensembler_from_config({"name": m["ensembler"], **m["ensembler_config"],
                                              "chunk_len": cfg.chunk_len, "action_dim": cfg.action_dim})
    assert dict(rebuilt.config)["source"] == "cont"
    # the exported step executes what the rebuilt ensembler makes of the exported chunks
    sess = ExportedPolicy.load(out).session()
    rng = np.random.default_rng(0)
    for _ in range(2):
        img = rng.integers(0, 256, (INPUT, INPUT, 3), dtype=np.uint8)
        got = sess.infer(img, "open the drawer", rng.normal(scale=0.2, size=8).astype(np.float32))
        pred = ChunkPrediction(got.cont[None], got.disc[None], None)
        _, want = jax.jit(rebuilt.step)(rebuilt.init(1), pred, np.ones(1, bool))
        assert got.horizon == int(want.horizon[0])
        np.testing.assert_allclose(got.mad, np.asarray(want.mad[0]), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(got.actions, got.cont)  # source=cont
