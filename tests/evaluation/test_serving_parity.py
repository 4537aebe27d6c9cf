"""What is evaluated is what is deployed: load_policy (the evaluator) and the exported artifact,
both from one training checkpoint, give identical action chunks on the same observation; and
loading either imports nothing from evla_jax.training except its checkpoint module."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.training import restore_worker as W

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
INSTR = ["pick up the ball and place it to the left", "open the drawer"]
FRAME = 64  # rendered frames; the debug model sees 56 x 56 after the loader's resize and the crop


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A LoRA (rank 4) checkpoint with the proprio token: the serving layout merges the adapters."""
    d = str(tmp_path_factory.mktemp("parity") / "run")
    W.write_checkpoint(d, use_proprio=True)
    return d


def test_evaluator_and_exported_artifact_give_identical_actions(run, tmp_path):
    import jax

    from evla_jax import export as E
    from evla_jax.evaluation import policy as P
    from evla_jax.export_runtime import ExportedPolicy

    pol = P.load_policy(run)
    c = pol.model_config
    assert c.fused_projections and c.lora_rank == 0 and not c.scan_layers  # the serving layout
    assert E.main(["--checkpoint", run, "--out", str(tmp_path / "export"), "--platforms", "cpu",
                   "--input-size", str(FRAME), "--ensembler", "cont"]) == 0
    art = ExportedPolicy.load(str(tmp_path / "export"))
    assert art.manifest["policy"]["center_crop_scale"] == pytest.approx(pol.crop_scale)

    g = np.random.default_rng(0)
    images = g.integers(0, 256, (3, FRAME, FRAME, 3), dtype=np.uint8)
    proprio = g.normal(scale=0.2, size=(3, 8)).astype(np.float32)
    task_ids = np.array([1, 0, 1])
    pol.bind(INSTR)
    got = jax.device_get(pol(images, proprio, task_ids))

    tokens, mask, start = art.tokenize([INSTR[i] for i in task_ids])
    np.testing.assert_array_equal(tokens, np.asarray(pol._tokens[0])[task_ids])  # same prompt layout
    ones = np.ones(3, bool)
    _, out = art.step(art.init_state(3), dict(image=images, tokens=tokens, token_mask=mask, action_start=start,
                                              proprio=proprio, query=ones, reset=ones, new_task=ones))
    for k in ("cont", "disc", "confidence"):
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(getattr(got, k)), err_msg=k)
    # informative outputs (not a constant both sides would share trivially), in the dataset's units
    assert np.ptp(got.cont) > 1e-3 and len(np.unique(got.disc)) > 3
    np.testing.assert_array_equal(np.asarray(out["actions"]), np.asarray(got.cont))  # "cont": the chunk as is


IMPORTS = textwrap.dedent("""
    import json, sys
    import evla_jax.evaluation, evla_jax.export, evla_jax.weights.export_hf
    from evla_jax.evaluation import control, libero, policy, report, rollout, sweep
    from evla_jax.checkpoints import restore_policy
    if len(sys.argv) > 1:  # the calls too: their lazy imports
        p = policy.load_policy(sys.argv[1])
        restore_policy(sys.argv[1])
    print(json.dumps(sorted(m for m in sys.modules if m.startswith("evla_jax.training"))))
""")


@pytest.mark.parametrize("call", [False, True], ids=["import", "load_policy"])
def test_evaluation_and_export_import_nothing_of_training(run, call):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", IMPORTS] + ([run] if call else []), capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    loaded = json.loads(r.stdout.strip().splitlines()[-1])
    assert loaded == []  # the checkpoints they restore from are a layer below training (evla_jax.checkpoints)
