"""Bad input, counted (issue 19): each case is caught where it enters the library, the error names
the problem and the fix, and nothing half-written is left behind.

  case                                         entry point                     error
  checkpoint folder of another model size      trainer.run (train.py resume)   CheckpointError
  statistics missing a dataset key             export_policy / DataIterator /  KeyError, ValueError
                                               load_statistics (corrupt file)
  RLDS dataset with a missing feature          RLDSDataset (make_dataset,      KeyError
                                               load_or_compute_statistics)
  corrupt export manifest                      ExportedPolicy.load             ExportError
  policy folder whose checksums do not match   ExportedPolicy.load (deploy's   ExportError
                                               LocalPolicy, serve_policy)
"""

from __future__ import annotations

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.export_runtime import ExportedPolicy, ExportError

Q = {"q01": [-1.0] * 7, "q99": [1.0] * 7}
STATS = {"libero_spatial_no_noops": {"action": Q, "proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}}


def files_under(folder) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


# -- a checkpoint folder of another model size ----------------------------------------------
def test_resuming_from_a_checkpoint_of_another_model_size_names_both(tmp_path):
    from evla_jax.training import trainer
    from evla_jax.checkpoints import CheckpointError, Checkpointer
    from tests.training.configs_for_tests import debug_config

    cfg = debug_config(str(tmp_path / "run"), steps=1, batch_size=2)
    other = json.loads(cfg.to_json_best_effort())
    other["model"]["size"] = "small"
    ck = Checkpointer(str(tmp_path / "run" / "checkpoints"), async_save=False)
    ck.save(4, {"w": np.zeros(3, np.float32)}, config=other, force=True)
    ck.close()
    before = files_under(tmp_path)
    with pytest.raises(CheckpointError) as e:
        trainer.run(cfg, progress=False, log=lambda s: None)
    msg = str(e.value)
    assert "another model" in msg and "size 'small'" in msg and "size 'debug'" in msg
    assert "new --config.workdir" in msg and "--config.model.size=small" in msg  # the two fixes
    assert files_under(tmp_path) == before  # nothing written: no metrics, no new step


# -- statistics missing a dataset key -------------------------------------------------------
def test_export_with_statistics_missing_the_dataset_key(tmp_path):
    from evla_jax.export import select_statistics

    with pytest.raises(KeyError) as e:
        select_statistics({"other_dataset": STATS["libero_spatial_no_noops"]}, "libero_spatial_no_noops")
    assert "no statistics for dataset 'libero_spatial_no_noops'" in str(e.value)
    assert "other_dataset" in str(e.value) and "--dataset=" in str(e.value)


def test_loader_with_statistics_missing_a_dataset_of_the_mixture(tmp_path):
    from evla_jax.data import make_dataset
    from evla_jax.data.statistics import compute_statistics
    from evla_jax.data.testing import make_fake_libero

    make_fake_libero(str(tmp_path), "libero_spatial_no_noops", episodes=2, steps=4, image_size=16, wrist=False)
    make_fake_libero(str(tmp_path), "evla_sim_real", episodes=2, steps=4, image_size=16, wrist=False)
    only_one = {"libero_spatial_no_noops": compute_statistics("libero_spatial_no_noops", str(tmp_path),
                                                              progress=False)}
    with pytest.raises(KeyError) as e:
        make_dataset([("libero_spatial_no_noops", 1.0), ("evla_sim_real", 1.0)], str(tmp_path),
                     batch_size=2, chunk=2, image_size=16, statistics=only_one)
    assert "no statistics for datasets ['evla_sim_real']" in str(e.value)
    assert "load_or_compute_statistics" in str(e.value)


@pytest.mark.parametrize("text,match", [('{"libero_spatial_no_noops": {"act', "not valid JSON"),
                                        ("[1, 2]", "must be a JSON object"),
                                        ('{"x": {"proprio": {}}}', "no 'action' statistics")])
def test_a_corrupt_statistics_file(tmp_path, text, match):
    from evla_jax.data.statistics import load_statistics

    path = tmp_path / "dataset_statistics.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        load_statistics(str(path))
    assert str(path) in str(e.value) or "x" in str(e.value)


# -- an RLDS dataset with a missing feature -------------------------------------------------
def test_an_rlds_dataset_without_a_feature_the_spec_reads(tmp_path):
    from evla_jax.data import load_or_compute_statistics, make_dataset
    from evla_jax.data.testing import make_fake_libero

    ds = make_fake_libero(str(tmp_path / "data"), "libero_spatial_no_noops", episodes=2, steps=4,
                          image_size=16, wrist=False)
    fpath = os.path.join(ds.path, "features.json")
    feats = json.load(open(fpath))
    obs = feats["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]
    del obs["observation"]["featuresDict"]["features"]["state"]  # written without proprio
    json.dump(feats, open(fpath, "w"))
    cache = tmp_path / "stats_cache"
    for enter in (lambda: load_or_compute_statistics("libero_spatial_no_noops", str(tmp_path / "data"),
                                                     cache_dir=str(cache), progress=False),
                  lambda: make_dataset([("libero_spatial_no_noops", 1.0)], str(tmp_path / "data"),
                                       batch_size=2, chunk=2, image_size=16)):
        with pytest.raises(KeyError) as e:
            enter()
        msg = str(e.value)
        assert "steps/observation/state" in msg and ds.path in msg
        assert "DatasetSpec" in msg and "evla_jax.data.write" in msg  # the two fixes
    assert not cache.exists()  # no statistics cached for a dataset that cannot be read


# -- exported policy folders ----------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from flax import nnx

    from evla_jax import export as E
    from evla_jax.models.config import get_model_config

    cfg = get_model_config("debug")
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    rng = np.random.default_rng(0)
    state = jax.tree_util.tree_map(
        lambda s: jnp.asarray(rng.normal(scale=0.3, size=s.shape), s.dtype)
        if jnp.issubdtype(s.dtype, jnp.floating) else jnp.zeros(s.shape, s.dtype), abstract)
    out = str(tmp_path_factory.mktemp("export") / "policy")
    E.export_policy(graphdef, state, cfg, STATS, None, out, platforms=("cpu",))
    return out


def _copy(exported, tmp_path):
    bad = str(tmp_path / "policy")
    shutil.copytree(exported, bad)
    return bad


def _edit_manifest(folder, fn):
    path = os.path.join(folder, "manifest.json")
    m = json.load(open(path))
    m = fn(m)
    with open(path, "w") as f:
        f.write(m if isinstance(m, str) else json.dumps(m))


@pytest.mark.parametrize("corrupt,match", [
    (lambda m: json.dumps(m)[:200], "not valid JSON"),  # truncated
    (lambda m: "\xff\xfe not json", "not valid JSON"),
    (lambda m: [m], "JSON list, not an object"),
    (lambda m: {**m, "files": {}}, "no checksum entry for .*policy_step.jaxexport"),  # would verify nothing
    (lambda m: {k: v for k, v in m.items() if k != "params"}, "lacks or mistypes params"),
    (lambda m: {**m, "files": {**m["files"], "params.safetensors": {"sha256": 5}}}, "malformed ones"),
    (lambda m: {**m, "model": {k: v for k, v in m["model"].items() if k != "chunk_len"}}, "'model' lacks"),
    (lambda m: {**m, "format": 99}, "export format 99"),
])
def test_a_corrupt_export_manifest(exported, tmp_path, corrupt, match):
    bad = _copy(exported, tmp_path)
    _edit_manifest(bad, corrupt)
    before = files_under(tmp_path)
    with pytest.raises(ExportError, match=match) as e:
        ExportedPolicy.load(bad)
    assert "re-export" in str(e.value)  # the fix
    assert files_under(tmp_path) == before


@pytest.mark.parametrize("victim", ["params.safetensors", "policy_step.jaxexport", "dataset_statistics.json"])
def test_a_policy_folder_whose_checksums_do_not_match(exported, tmp_path, victim):
    from deploy.policy import LocalPolicy

    bad = _copy(exported, tmp_path)
    p = os.path.join(bad, victim)
    data = bytearray(open(p, "rb").read())
    data[len(data) // 2] ^= 0x01  # one bit, same size
    open(p, "wb").write(bytes(data))
    for enter in (ExportedPolicy.load, LocalPolicy):  # the library, and where deploy enters it
        with pytest.raises(ExportError) as e:
            enter(bad)
        assert f"{victim} does not match its sha256" in str(e.value)
        assert "copy it again or re-export" in str(e.value)
