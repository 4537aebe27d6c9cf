"""The one trained-policy constructor (evla_jax/trained_policy.py) and what uses it.

End to end with a chunk length other than 8 (issue 42: the evaluator built its ensemblers at the
defaults 8 / 7): the debug model with chunk length 4 is trained a few steps through
train_from_config, then evaluated in the twin with three ensemblers (a tiny sweep) and exported;
the exported program and the evaluator give the same chunks on the same frames. The rules the
constructor holds once (dataset, crop, action mode) are checked on hand cases.
"""

from __future__ import annotations

import numpy as np
import pytest

from evla_jax import trained_policy as T
from evla_jax.actions.ensemblers import ChunkPrediction

K = 4


@pytest.fixture(scope="module")
def run_k4(tmp_path_factory):
    from configs.sim import get_config
    from evla_jax.recipes.pipeline import train_from_config

    c = get_config("debug")
    c.workdir = str(tmp_path_factory.mktemp("k4") / "run")
    c.data.source = "memory"  # the expert's episodes collected in RAM: no TensorFlow, nothing written
    c.collect.tasks = "open_drawer"
    c.collect.episodes, c.collect.val_episodes = 2, 0
    c.model.overrides.chunk_len = K
    c.train.steps = c.optim.total_steps = c.train.save_every = 2
    c.train.async_save = False
    c.eval.enabled = False
    train_from_config(c, log=lambda *a: None, progress=False)
    return c.workdir


def test_the_constructor_binds_the_model_sizes(run_k4):
    tp = T.create_trained_policy(run_k4)
    assert (tp.chunk_len, tp.action_dim) == (K, 7) and tp.model_config.chunk_len == K
    assert tp.dataset == "evla_sim_real_debug" and tp.action_mode == "delta"
    assert tp.crop_scale == pytest.approx(0.9)  # configs/sim.py:debug trains with augmentation
    assert tp.transform.chunk == K and tp.transform.statistics[0].name == tp.dataset
    z = np.zeros((2, K, 7), np.float32)
    for name in ("adahorizon", "act_temporal", "cogact", "adahorizon_norm"):
        ens, cfg = tp.make_ensembler(name)
        assert cfg["name"] == name
        _, out = ens.step(ens.init(2), ChunkPrediction(z, z, z), np.ones(2, bool))  # 8 / 7 defaults raise here
        assert np.shape(out.actions) == (2, K, 7)
    with pytest.raises(ValueError, match="chunk_len=8"):
        tp.make_ensembler({"name": "cont", "chunk_len": 8})


def test_a_chunk_of_four_is_evaluated_and_exported_alike(run_k4, tmp_path):
    import jax

    from evla_jax import export as E
    from evla_jax.evaluation import evaluate, policy as P
    from evla_jax.export_runtime import ExportedPolicy

    pol = P.load_policy(run_k4)
    assert pol.chunk_len == K
    r = evaluate(pol, "real", ["adahorizon", "act_temporal", "cont"], episodes_per_task=1, num_envs=3,
                 seed=11, tasks=["open_drawer"], max_steps=12, videos=0, progress=False, backend="cpu")
    assert sum(c["episodes"] for c in r["per_cell"].values()) == 3
    assert set(r["per_cell"]) == {"real/adahorizon", "real/act_temporal", "real/cont"}

    out = str(tmp_path / "export")
    assert E.main(["--checkpoint", run_k4, "--out", out, "--platforms", "cpu", "--ensembler", "cont",
                   "--input-size", "64"]) == 0
    art = ExportedPolicy.load(out)
    assert art.manifest["model"]["chunk_len"] == K
    assert art.manifest["policy"]["center_crop_scale"] == pytest.approx(pol.crop_scale)
    g = np.random.default_rng(0)
    images = g.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    instr = ["open the drawer"] * 2
    pol.bind(instr)
    got = jax.device_get(pol(images, np.zeros((2, 8), np.float32), np.array([0, 1])))
    tokens, mask, start = art.tokenize(instr)
    ones = np.ones(2, bool)
    _, o = art.step(art.init_state(2), dict(image=images, tokens=tokens, token_mask=mask, action_start=start,
                                            query=ones, reset=ones, new_task=ones))
    assert np.shape(o["actions"]) == (2, K, 7)
    for k in ("cont", "disc", "confidence"):
        np.testing.assert_array_equal(np.asarray(o[k]), np.asarray(getattr(got, k)), err_msg=k)


def test_dataset_choice_is_one_rule():
    table = {"a": {}, "b": {}}
    assert T.choose_dataset(table, "b", {"data": {"datasets": [["a", 1.0]]}}) == "b"  # given wins
    assert T.choose_dataset(table, None, {"data": {"datasets": [["b", 1.0], ["a", 1.0]]}}) == "b"  # run's first
    assert T.choose_dataset({"only": {}}, None, {"data": {"datasets": [["lerobot:/x", 1.0]]}}) == "only"
    with pytest.raises(ValueError, match="--dataset"):
        T.choose_dataset(table, None, {})
    with pytest.raises(KeyError, match="'c'"):
        T.choose_dataset(table, "c", None)
    with pytest.raises(ValueError, match="empty"):
        T.choose_dataset({}, None, None)


def test_an_unknown_dataset_is_an_error_naming_the_fix_not_delta():
    assert T.action_mode_of("evla_sim_real_debug") == "delta"
    assert T.action_mode_of("lerobot:/data/x", "absolute") == "absolute"
    with pytest.raises(ValueError, match="action_mode='delta' or 'absolute'"):
        T.action_mode_of("lerobot:/data/x")
    with pytest.raises(ValueError, match="use 'delta' or 'absolute'"):
        T.action_mode_of("evla_sim_real_debug", "relative")


def test_the_crop_follows_the_run_config():
    assert T.trained_with_crop({"data": {"augment": False}}) is False
    assert T.trained_with_crop({"data": {"augment": True}}) is True
    assert T.trained_with_crop({}) is True  # configs/common.py's default
