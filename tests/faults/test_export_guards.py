"""The exported policy's folder and session (issue 45), on one small export of the debug model:

  * an edited manifest whose sizes disagree with the artifact (input_image_size, action_dim,
    chunk_len, or not an integer) is refused on load, in one line naming the field, the value and
    the artifact's own value, instead of a JAX shape mismatch deep in the first call; run_arm.py
    says it in one line;
  * --overwrite replaces an earlier export and nothing else: a user's folder (or a file) is
    refused before any work, and its files survive;
  * the session's reset flags: an episode's first call resets the ensembler, the calls after it
    carry its state (ACT's temporal ensembling, AdaHorizon's counters), `reset()` resets it again
    and only `reset(new_task=True)` resets the per-task state. Bug guarded: a session that treats
    every call as a new task (the flags never cleared), which no output check of one call sees.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.export_runtime import ExportedPolicy, ExportError

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
STATS = {"evla_sim_real": {"action": {"q01": [-0.02] * 6 + [0.0], "q99": [0.02] * 6 + [1.0],
                                      "mask": [True] * 6 + [False]},
                           "proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}}


def files_under(folder) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def run(args, timeout=300):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.pop("EVLA_DEBUG", None)
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def one_line(stderr: str, prog: str) -> str:
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: "), stderr[-3000:]
    return lines[0]


def _model():
    from flax import nnx

    from evla_jax.models.config import get_model_config

    cfg = get_model_config("debug")
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    rng = np.random.default_rng(0)
    state = jax.tree_util.tree_map(
        lambda s: jnp.asarray(rng.normal(scale=0.3, size=s.shape), s.dtype)
        if jnp.issubdtype(s.dtype, jnp.floating) else jnp.zeros(s.shape, s.dtype), abstract)
    return cfg, graphdef, state


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from evla_jax import export as E

    cfg, graphdef, state = _model()
    out = str(tmp_path_factory.mktemp("export") / "policy")
    E.export_policy(graphdef, state, cfg, STATS, None, out, ensembler="act_temporal", platforms=("cpu",),
                    serving_layout="fused")
    return out


def _edited(exported, tmp_path, section, key, value):
    bad = str(tmp_path / "policy")
    shutil.copytree(exported, bad)
    path = os.path.join(bad, "manifest.json")
    m = json.load(open(path))
    m[section][key] = value
    json.dump(m, open(path, "w"))
    return bad


@pytest.mark.parametrize("section,key,value,match", [
    ("policy", "input_image_size", 999, r"policy.input_image_size=999 \(the artifact's is \d+\)"),
    ("model", "action_dim", 3, r"model.action_dim=3 \(the artifact's is 7\)"),
    ("model", "chunk_len", 0, r"model.chunk_len=0 must be positive integers"),
    ("policy", "input_image_size", "64", r"policy.input_image_size='64' must be positive integers"),
    ("model", "use_wrist", True, r"model.use_wrist=True \(the artifact's is False\)"),
])
def test_manifest_sizes_that_disagree_with_the_artifact(exported, tmp_path, section, key, value, match):
    bad = _edited(exported, tmp_path, section, key, value)
    before = files_under(tmp_path)
    with pytest.raises(ExportError, match=match) as e:
        ExportedPolicy.load(bad)
    assert "re-export" in str(e.value) and "\n" not in str(e.value)
    assert files_under(tmp_path) == before


def test_run_arm_with_an_edited_manifest_is_one_line(exported, tmp_path):
    bad = _edited(exported, tmp_path, "policy", "input_image_size", 999)
    p = run(["deploy/run_arm.py", f"--policy={bad}", "--max-steps=2"])
    assert p.returncode == 1, p.stderr[-2000:]
    line = one_line(p.stderr, "run_arm.py")
    assert "input_image_size=999" in line and "re-export" in line


# ----------------------------------------------------------------------------- --overwrite


def _user_folder(path):
    os.makedirs(path)
    with open(os.path.join(path, "thesis.tex"), "w") as f:
        f.write("years of work")
    os.makedirs(os.path.join(path, "figs"))
    with open(os.path.join(path, "figs", "a.png"), "wb") as f:
        f.write(b"\x89PNG")
    return files_under(path)


def test_export_overwrite_replaces_an_export_and_refuses_a_users_folder(exported, tmp_path):
    from evla_jax import export as E

    cfg, graphdef, state = _model()
    user = str(tmp_path / "mine")
    kept = _user_folder(user)
    with pytest.raises(FileExistsError, match="not a policy export that evla_jax wrote .*nothing was deleted"):
        E.export_policy(graphdef, state, cfg, STATS, None, user, platforms=("cpu",), overwrite=True)
    assert files_under(user) == kept
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    with pytest.raises(FileExistsError, match="is a file or a link"):
        E.export_policy(graphdef, state, cfg, STATS, None, str(a_file), platforms=("cpu",), overwrite=True)
    assert a_file.read_text() == "mine"
    # an earlier export is replaced, whole: no file of the old one is left over
    again = str(tmp_path / "again")
    shutil.copytree(exported, again)
    with open(os.path.join(again, "stale.bin"), "wb") as f:
        f.write(b"old")
    E.export_policy(graphdef, state, cfg, STATS, None, again, ensembler="cont", platforms=("cpu",),
                    overwrite=True, serving_layout="fused")
    assert ExportedPolicy.load(again).ensembler == "cont" and not os.path.exists(os.path.join(again, "stale.bin"))
    assert [n for n in os.listdir(tmp_path) if n.startswith(".")] == []  # no temporary folder left


def test_export_cli_overwrite_of_a_users_folder_and_bad_json_are_one_line(tmp_path):
    user = str(tmp_path / "mine")
    kept = _user_folder(user)
    p = run(["-m", "evla_jax.export", f"--checkpoint={tmp_path}/no_run", f"--out={user}", "--overwrite"])
    assert p.returncode == 1
    line = one_line(p.stderr, "evla_jax.export")
    assert user in line and "nothing was deleted" in line and "another --out" in line
    assert files_under(user) == kept
    p = run(["-m", "evla_jax.export", f"--checkpoint={tmp_path}/no_run", f"--out={tmp_path}/x",
             "--ensembler-config={bad"])
    assert p.returncode == 1
    line = one_line(p.stderr, "evla_jax.export")
    assert "--ensembler-config='{bad' is not valid JSON" in line and '{"threshold": 0.03}' in line
    assert sorted(os.listdir(tmp_path)) == ["mine"]


# ----------------------------------------------------------------------------- the session's reset flags


def test_the_session_resets_at_an_episodes_start_and_carries_state_after(exported):
    policy = ExportedPolicy.load(exported)
    seen = []
    real_step = policy.step

    def spy(state, inputs):
        seen.append((bool(inputs["reset"][0]), bool(inputs["new_task"][0])))
        return real_step(state, inputs)

    policy.step = spy
    S = policy.input_size
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (S, S, 3), dtype=np.uint8) for _ in range(3)]
    instr = "pick up the ball and place it to the left"
    proprio = np.zeros(policy.proprio_dim, np.float32)
    session = policy.session()
    got = [session.infer(f, instr, proprio=proprio).actions for f in frames]
    session.reset()
    session.infer(frames[0], instr, proprio=proprio)
    session.reset(new_task=True)
    session.infer(frames[0], instr, proprio=proprio)
    assert seen == [(True, True), (False, False), (False, False), (True, False), (True, True)]
    # the same stream through the raw batched call: the second and third calls carry ACT's
    # overlapping chunks, so they differ from a fresh episode's output on the same frame
    state = policy.init_state(1)
    tokens, mask, start = policy.tokenize([instr])
    want, fresh = [], []
    for i, f in enumerate(frames):
        inputs = dict(image=f[None], tokens=tokens, token_mask=mask, action_start=start, query=np.ones(1, bool),
                      reset=np.array([i == 0]), new_task=np.array([i == 0]))
        if policy.use_proprio:
            inputs["proprio"] = proprio[None]
        state, out = real_step(state, inputs)
        want.append(np.asarray(out["actions"][0]))
        _, alone = real_step(policy.init_state(1), dict(inputs, reset=np.ones(1, bool), new_task=np.ones(1, bool)))
        fresh.append(np.asarray(alone["actions"][0]))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-7)
    assert np.abs(want[1] - fresh[1]).max() > 1e-6 and np.abs(want[2] - fresh[2]).max() > 1e-6
