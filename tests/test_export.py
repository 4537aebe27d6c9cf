"""The exported policy: loaded in a fresh process (jax + numpy + safetensors only), it gives the
same actions as the in-memory policy built from the pieces it was exported from (the shared
PolicyTransform, the model's predict, unnormalization and the AdaHorizon ensembler, carried
over two calls); the folder's manifest, checksums, symbolic batch and atomic write."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax import export as E
from evla_jax.export_runtime import ExportedPolicy, ExportError

DATASET = "evla_sim_exporttest"
INPUT = 128  # frames the artifact takes (the simulated camera's); the debug model sees 56 x 56
INSTRUCTIONS = ["pick up the ball and place it to the left", "open the drawer", "stack the red block"]


def _stats():
    rng = np.random.default_rng(3)
    q01 = np.concatenate([rng.uniform(-0.05, -0.01, 6), [0.0]])
    q99 = np.concatenate([rng.uniform(0.01, 0.05, 6), [1.0]])
    arr = lambda lo, hi, mask: {"mean": list((lo + hi) / 2), "std": list(hi - lo), "min": list(lo),  # noqa: E731
                                "max": list(hi), "q01": list(lo), "q99": list(hi), "mask": mask}
    return {DATASET: {"action": arr(q01, q99, [True] * 6 + [False]),
                      "proprio": arr(np.full(8, -0.3), np.full(8, 0.4), [True] * 8),
                      "num_transitions": 100, "num_trajectories": 4}}


@pytest.fixture(scope="module")
def model():
    """The debug model (with the proprio token) and random weights of its exact shapes."""
    from flax import nnx

    from evla_jax.models.config import get_model_config

    cfg = get_model_config("debug", use_proprio=True, prompt="bare")  # a non-default prompt travels
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    rng = np.random.default_rng(0)

    def fill(s):
        if jnp.issubdtype(s.dtype, jnp.floating):
            return jnp.asarray(rng.normal(scale=0.3, size=s.shape), s.dtype)
        return jnp.zeros(s.shape, s.dtype)

    return cfg, graphdef, jax.tree_util.tree_map(fill, abstract)


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory):
    cfg, graphdef, state = model
    out = str(tmp_path_factory.mktemp("export") / "policy")
    E.export_policy(graphdef, state, cfg, _stats(), None, out, input_image_size=INPUT)
    return out


def _inputs(step: int):
    rng = np.random.default_rng(10 + step)
    return (rng.integers(0, 256, (3, INPUT, INPUT, 3), dtype=np.uint8),
            rng.normal(scale=0.2, size=(3, 8)).astype(np.float32))


def _reference(model):
    """The in-memory policy: PolicyTransform -> predict -> unnormalize -> AdaHorizon, twice."""
    from evla_jax.actions.ensemblers import ChunkPrediction
    from evla_jax.actions.registry import get_ensembler
    from evla_jax.actions.tokenizer import ByteTokenizer
    from evla_jax.data.statistics import DatasetStatistics
    from evla_jax.models import vla
    from evla_jax.transforms import PolicyTransform

    cfg, graphdef, state = model
    tf = PolicyTransform.from_config(cfg, [DatasetStatistics.from_json(_stats())], ByteTokenizer(),
                                     use_proprio=True)
    predict = jax.jit(vla.predict, static_argnums=0)
    ens = get_ensembler("adahorizon")
    ens_state = ens.init(3)
    outs = []
    for step in range(2):
        images, proprio = _inputs(step)
        obs = tf.inference_obs(images, INSTRUCTIONS, proprio)
        out = predict(graphdef, state, obs)
        pred = ChunkPrediction(cont=tf.unnormalize_actions(out.cont_actions),
                               disc=tf.unnormalize_actions(out.disc_actions), confidence=out.disc_confidence)
        ens_state, eo = ens.step(ens_state, pred, jnp.ones(3, bool))
        outs.append({"actions": eo.actions, "horizon": eo.horizon, "mad": eo.mad, "cont": pred.cont,
                     "disc": pred.disc, "confidence": pred.confidence})
    return jax.device_get(outs)


FRESH = textwrap.dedent("""
    import json, sys
    import numpy as np
    from evla_jax.export_runtime import ExportedPolicy
    folder, inputs, out_file = sys.argv[1:4]
    x = np.load(inputs)
    instructions = json.loads(str(x["instructions"]))
    p = ExportedPolicy.load(folder)
    state = p.init_state(3)
    tokens, mask, start = p.tokenize(instructions)
    res = {}
    for step in range(2):
        images, proprio = x[f"images_{step}"], x[f"proprio_{step}"]
        state, out = p.step(state, dict(image=images, tokens=tokens, token_mask=mask, action_start=start,
                                        proprio=proprio, query=np.ones(3, bool), reset=np.full(3, step == 0),
                                        new_task=np.full(3, step == 0)))
        res.update({f"{k}_{step}": np.asarray(v) for k, v in out.items()})
    s = p.session()  # batch 1 through the convenience API: row 0 of the first call
    one = s.infer(x["images_0"][0], instructions[0], x["proprio_0"][0])
    res["session_actions"], res["session_horizon"] = one.actions, one.horizon
    np.savez(out_file, **res)
    heavy = sorted(m for m in sys.modules if m.startswith(("evla_jax.models", "evla_jax.training",
                   "evla_jax.data", "evla_jax.export", "flax", "tensorflow", "optax", "orbax"))
                   and m != "evla_jax.export_runtime")
    print(json.dumps(heavy))
""")


def test_exported_policy_matches_the_in_memory_policy_in_a_fresh_process(model, exported, tmp_path):
    inputs, out_file = str(tmp_path / "in.npz"), str(tmp_path / "out.npz")
    arrays = {}
    for step in range(2):
        arrays[f"images_{step}"], arrays[f"proprio_{step}"] = _inputs(step)
    np.savez(inputs, instructions=json.dumps(INSTRUCTIONS), **arrays)
    env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", FRESH, exported, inputs, out_file], capture_output=True,
                       text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == []  # no model/training/data code loaded
    got = np.load(out_file)
    ref = _reference(model)
    for step in range(2):
        for k in ("cont", "disc", "mad", "actions", "confidence"):
            np.testing.assert_allclose(got[f"{k}_{step}"], ref[step][k], atol=2e-5, rtol=1e-5, err_msg=k)
        np.testing.assert_array_equal(got[f"horizon_{step}"], ref[step]["horizon"])
    # the outputs are informative, not a constant the comparison would pass trivially
    assert np.ptp(ref[0]["cont"]) > 1e-3 and len(np.unique(ref[0]["disc"])) > 3
    np.testing.assert_allclose(got["session_actions"], ref[0]["actions"][0], atol=2e-5)
    assert int(got["session_horizon"]) == int(ref[0]["horizon"][0])


def test_manifest_describes_a_portable_artifact(exported, model):
    m = json.load(open(os.path.join(exported, "manifest.json")))
    assert m["platforms"] == ["cpu", "cuda"] and m["versions"]["jax"] == jax.__version__
    assert m["inputs"]["image"]["shape"] == ["b", INPUT, INPUT, 3]  # symbolic batch
    assert m["inputs"]["proprio"]["shape"] == ["b", 8]
    assert m["outputs"]["actions"]["shape"] == ["b", 8, 7]
    assert m["policy"]["action_mode"] == "delta" and m["policy"]["dataset"] == DATASET  # from its DatasetSpec
    assert m["policy"]["ensembler"] == "adahorizon" and m["tokenizer"]["kind"] == "byte"
    assert m["model"]["prompt"] == "bare"  # the runtime tokenizes as the policy was trained
    assert set(m["files"]) == {"policy_step.jaxexport", "policy_init.jaxexport", "params.safetensors",
                               "dataset_statistics.json"}
    cfg, _, state = model
    # the default serving layout merges LoRA (the fused kernels hold exactly the base weights)
    from evla_jax.models.inference import prepare_inference

    assert m["model"]["serving_layout"] == "fused"  # "auto" with no measured table for this size
    assert m["model"]["serving_choice"]["rule"] and m["params"]["encoding"] == {}
    serving = prepare_inference(cfg, state)[2]
    assert m["params"]["count"] == sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(serving))
    assert not any("lora" in n for n in m["params"]["names"])
    assert any("qkv_proj" in n for n in m["params"]["names"])
    blob = open(os.path.join(exported, "policy_step.jaxexport"), "rb").read()
    assert len(blob) < 2_000_000  # the weights travel in params.safetensors, not in the artifact


def test_corrupt_or_missing_files_are_refused(exported, tmp_path):
    import shutil

    bad = str(tmp_path / "bad")
    shutil.copytree(exported, bad)
    with open(os.path.join(bad, "params.safetensors"), "r+b") as f:
        f.seek(-4, 2)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(ExportError, match="sha256"):
        ExportedPolicy.load(bad)
    os.remove(os.path.join(bad, "policy_init.jaxexport"))
    with pytest.raises(ExportError, match="missing"):
        ExportedPolicy.load(bad)
    with pytest.raises(ExportError, match="manifest"):
        ExportedPolicy.load(str(tmp_path))


def test_export_refuses_bad_requests_and_writes_atomically(model, exported, tmp_path, monkeypatch):
    cfg, graphdef, state = model
    with pytest.raises(FileExistsError, match="overwrite"):
        E.export_policy(graphdef, state, cfg, _stats(), None, exported)
    two = {**_stats(), "other": _stats()[DATASET]}
    with pytest.raises(ValueError, match="--dataset"):
        E.export_policy(graphdef, state, cfg, two, None, str(tmp_path / "x"))
    with pytest.raises(ValueError, match="action_mode"):
        E.export_policy(graphdef, state, cfg, {"mystery": _stats()[DATASET]}, None, str(tmp_path / "x"))
    with pytest.raises(ValueError, match="serving layout"):
        E.export_policy(graphdef, state, cfg, _stats(), None, str(tmp_path / "x"), serving_layout="int3")
    monkeypatch.setattr(E, "sha256_file", lambda p: (_ for _ in ()).throw(OSError("disk full")))
    target = tmp_path / "atomic"
    with pytest.raises(OSError, match="disk full"):
        E.export_policy(graphdef, state, cfg, _stats(), None, str(target), platforms=("cpu",))
    assert not target.exists() and not [p for p in os.listdir(tmp_path) if ".tmp-" in p]



def _run_in_process(folder):
    """The exported folder's two steps on _inputs, in this process (FRESH's loop)."""
    p = ExportedPolicy.load(folder)
    state = p.init_state(3)
    tokens, mask, start = p.tokenize(INSTRUCTIONS)
    outs = []
    for step in range(2):
        images, proprio = _inputs(step)
        state, out = p.step(state, dict(image=images, tokens=tokens, token_mask=mask, action_start=start,
                                        proprio=proprio, query=np.ones(3, bool), reset=np.full(3, step == 0),
                                        new_task=np.full(3, step == 0)))
        outs.append(jax.device_get(out))
    return p, outs


def test_int8_export_by_the_auto_rule_round_trips(model, tmp_path):
    """--serving-layout=auto with a measured table that makes int8 the fastest within the bar: the
    artifact serves int8 weights and gives the in-process int8 layout's actions."""
    from evla_jax.models.inference import to_serving_layout, weight_bytes

    cfg, graphdef, state = model
    table = tmp_path / "table.json"
    ok = dict(batch=1, kl_bins_max=1e-4, ids_equal=1.0, cont_rel=1e-2)
    table.write_text(json.dumps({cfg.name: {"rows": [dict(layout="fused", median_ms=2.0, **ok),
                                                     dict(layout="int8", median_ms=1.5, **ok),
                                                     dict(layout="int4", median_ms=1.0, **dict(ok, cont_rel=0.5))]}}))
    out = E.export_policy(graphdef, state, cfg, _stats(), None, str(tmp_path / "int8"), input_image_size=INPUT,
                          platforms=("cpu",), serving_table=str(table))
    m = json.load(open(os.path.join(out, "manifest.json")))
    assert m["model"]["serving_layout"] == "int8" and m["model"]["weight_quant"] == "int8"
    assert m["model"]["serving_choice"]["median_ms"] == 1.5
    p, got = _run_in_process(out)
    qweights = [x for n, x in zip(m["params"]["names"], p.params) if "qweight" in n]
    assert qweights and all(x.dtype == jnp.int8 for x in qweights)
    cfg_i, graphdef_i, state_i = to_serving_layout(cfg, state, "int8")
    assert m["params"]["device_bytes"] == weight_bytes(state_i)
    ref = _reference((cfg_i, graphdef_i, state_i))
    for step in range(2):
        for k in ("cont", "disc", "actions"):
            np.testing.assert_allclose(got[step][k], ref[step][k], atol=2e-5, rtol=1e-5, err_msg=k)
        np.testing.assert_array_equal(got[step]["horizon"], ref[step]["horizon"])
    # and int8 is not a copy of the float policy: the quantization changes the continuous actions
    assert np.abs(np.asarray(ref[0]["cont"]) - np.asarray(_reference(model)[0]["cont"])).max() > 0


def test_int4_and_fp8_parameters_survive_the_file():
    """safetensors has no int4 / float8: encode_param / decode_param carry them bit-exactly."""
    from evla_jax.export_runtime import decode_param, encode_param

    rng = np.random.default_rng(0)
    q4 = rng.integers(-8, 8, size=(5, 7)).astype(np.int8)  # 35 nibbles: odd, padded
    for x, kind in ((q4.astype(jnp.int4), "int4x2"),
                    (rng.normal(size=(4, 6)).astype(jnp.float8_e4m3fn), "uint8_bits"),
                    (rng.normal(size=(3,)).astype(np.float32), None)):
        stored, enc = encode_param(x)
        assert enc == kind and stored.dtype in (np.uint8, np.float32)
        back = decode_param(stored, enc, x.shape, x.dtype)
        assert back.dtype == x.dtype and back.shape == x.shape
        np.testing.assert_array_equal(back.astype(np.float32), np.asarray(x).astype(np.float32))
    assert encode_param(q4.astype(jnp.int4))[0].size == 18  # two per byte
    # the nibble order is the documented one: element 0 low, element 1 high
    assert encode_param(np.array([1, -2], jnp.int4))[0].tolist() == [0x01 | (0xE << 4)]
    with pytest.raises(ExportError, match="packed bytes"):
        decode_param(np.zeros(3, np.uint8), "int4x2", (5, 7), jnp.int4)


def test_run_arm_drives_the_simulated_arm_with_the_exported_policy(exported, capsys):
    """python deploy/run_arm.py --policy=EXPORT: the artifact inside the loop (random weights, so
    only the plumbing is checked: frames of the right size, AdaHorizon's horizons, IK, the arm)."""
    from deploy import run_arm

    assert run_arm.main([f"--policy={exported}", "--max-steps=12", "--ik=jax"]) == 0
    out = capsys.readouterr().out
    assert "policy: export" in out and "(delta actions)" in out
    assert "12 steps, ended by max_steps" in out or "ended by success" in out
    calls = int(out.split(" policy calls")[0].rsplit(" ", 1)[-1])
    assert 12 / 8 <= calls <= 12 / 4  # AdaHorizon executes 4..8 actions of each chunk

@pytest.mark.slow
def test_cli_exports_a_training_checkpoint(tmp_path):
    """train.py's checkpoint (1 step of the debug config on fake data) -> python -m evla_jax.export."""
    from evla_jax.training import trainer
    from tests.training.configs_for_tests import debug_config

    stats = {"libero_spatial_no_noops": _stats()[DATASET]}
    cfg = debug_config(str(tmp_path / "run"), steps=1, batch_size=2)
    trainer.run(cfg, statistics=stats, progress=False, log=lambda s: None)
    out = str(tmp_path / "export")
    assert E.main(["--checkpoint", str(tmp_path / "run"), "--out", out, "--platforms", "cpu"]) == 0
    m = json.load(open(os.path.join(out, "manifest.json")))
    assert m["source"]["step"] == 1 and m["policy"]["dataset"] == "libero_spatial_no_noops"
    assert m["policy"]["center_crop_scale"] == (0.9 if cfg.data.augment else 1.0)
    p = ExportedPolicy.load(out)
    step = p.session().infer(np.zeros((p.input_size, p.input_size, 3), np.uint8), "pick up the ball")
    assert step.actions.shape == (8, 7) and 4 <= step.horizon <= 8 and np.all(np.isfinite(step.actions))


def _export_cli_with_stubs(monkeypatch, tmp_path, config: dict, flag: list):
    """`python -m evla_jax.export` on a stubbed checkpoint whose saved config is `config`, with the
    export itself stubbed: returns the (args, kwargs) export_policy was called with."""
    meta = {"config": config, "dataset_statistics": _stats(), "directory": "/run/checkpoints", "step": 7}
    from evla_jax import checkpoints

    monkeypatch.setattr(checkpoints, "restore_policy", lambda *a, **k: ("mcfg", "graphdef", "params", meta))
    calls = []
    monkeypatch.setattr(E, "export_policy", lambda *a, **k: calls.append((a, k)) or k.get("out", "out"))
    assert E.main(["--checkpoint", str(tmp_path), "--out", "/tmp/never-written", "--platforms", "cpu"] + flag) == 0
    ((args, kw),) = calls
    return args, kw


@pytest.mark.parametrize("augment,flag,want", [(True, [], 0.9), (False, [], 1.0), (True, ["--center-crop", "0.8"], 0.8),
                                               (None, [], 0.9)])
def test_cli_crop_default_follows_the_run(monkeypatch, tmp_path, augment, flag, want):
    """CI's slice of the slow test above: `python -m evla_jax.export` crops 0.9 of the area when the
    run trained with crop augmentation (config data.augment), 1.0 when it did not, and
    --center-crop overrides both. A config that never says is read as configs/common.py's default
    (augment=True), the evaluator's rule too (trained_policy.trained_with_crop: one rule since issue
    42; export used to read it as False). The checkpoint and the export itself are stubbed."""
    config = {"model": {"tokenizer": None}, "data": {} if augment is None else {"augment": augment}}
    args, kw = _export_cli_with_stubs(monkeypatch, tmp_path, config, flag)
    assert kw["center_crop_scale"] == want and kw["source"] == {"checkpoint": "/run/checkpoints", "step": 7}
    assert args[:3] == ("graphdef", "params", "mcfg")


@pytest.mark.parametrize("eval_section,flag,want", [({"ensembler": "cont"}, [], "cont"), ({}, [], "adahorizon"),
                                                    (None, [], "adahorizon"),
                                                    ({"ensembler": "cont"}, ["--ensembler", "ar"], "ar")])
def test_cli_ensembler_default_is_the_one_the_run_was_evaluated_with(monkeypatch, tmp_path, eval_section, flag, want):
    """The artifact executes chunks the way the run's own evaluation did (config eval.ensembler),
    unless --ensembler says otherwise; a run that never named one gets AdaHorizon."""
    config = {"model": {"tokenizer": None}, "data": {}}
    if eval_section is not None:
        config["eval"] = eval_section
    _, kw = _export_cli_with_stubs(monkeypatch, tmp_path, config, flag)
    assert kw["ensembler"] == want


def test_a_word_tokenized_checkpoint_exports_with_its_tokenizer(tmp_path):
    """A run trained with model.tokenizer="builtin:words" (configs/sim.py:cpu's): the manifest names
    the built-in tokenizer, the runtime tokenizes as training did, the restored policy reads it too,
    and the Hugging Face export (which cannot carry it) refuses by name instead of writing bytes."""
    from evla_jax.actions import tokenizer as tok
    from evla_jax.evaluation.policy import load_policy
    from evla_jax.training import trainer
    from evla_jax.weights import export_hf
    from tests.training.configs_for_tests import debug_config

    stats = {"libero_spatial_no_noops": _stats()[DATASET]}
    cfg = debug_config(str(tmp_path / "run"), steps=1, batch_size=2)
    cfg.model.tokenizer = "builtin:words"
    cfg.model.overrides.vocab_size = 259 + len(tok.WORDS) + 256
    trainer.run(cfg, statistics=stats, progress=False, log=lambda s: None)
    out = str(tmp_path / "export")
    assert E.main(["--checkpoint", str(tmp_path / "run"), "--out", out, "--platforms", "cpu"]) == 0
    m = json.load(open(os.path.join(out, "manifest.json")))
    assert m["tokenizer"] == {"kind": "builtin", "name": "builtin:words", "file": None}
    p = ExportedPolicy.load(out)
    assert isinstance(p.tokenizer, tok.WordTokenizer)
    want = tok.build_tokens(tok.WordTokenizer(), INSTRUCTIONS, p.chunk_len * p.action_dim, p.max_tokens,
                            prompt=p.prompt)
    for got, ref in zip(p.tokenize(INSTRUCTIONS), want):
        np.testing.assert_array_equal(got, ref)
    assert want[2][1] == len(tok.prompt_ids(tok.WordTokenizer(), INSTRUCTIONS[1], p.prompt))
    step = p.session().infer(np.zeros((p.input_size, p.input_size, 3), np.uint8), "open the drawer")
    assert step.actions.shape == (8, 7) and np.all(np.isfinite(step.actions))
    assert isinstance(load_policy(str(tmp_path / "run")).tokenizer, tok.WordTokenizer)
    with pytest.raises(export_hf.ExportError, match="builtin:words"):
        export_hf.export_run(str(tmp_path / "run"), str(tmp_path / "hf"))
    assert not os.path.exists(tmp_path / "hf")


def test_a_checkpoint_whose_tokenizer_outgrows_its_vocab_is_refused(monkeypatch):
    """The debug model's 515 ids hold only the byte tokenizer's: restored with builtin:words it
    would read word ids as action bins; load_policy refuses before building anything."""
    from evla_jax.evaluation.policy import load_policy
    from evla_jax.models.config import get_model_config
    from evla_jax import checkpoints

    meta = {"config": {"model": {"tokenizer": "builtin:words"}, "data": {}}, "directory": "/run/checkpoints",
            "dataset_statistics": _stats(), "step": 1}
    monkeypatch.setattr(checkpoints, "restore_policy",
                        lambda *a, **k: (get_model_config("debug"), None, None, meta))
    with pytest.raises(ValueError, match="vocab_size to at least 572"):
        load_policy("/run")
