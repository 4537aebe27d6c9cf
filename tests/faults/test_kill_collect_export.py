"""Killed dataset writes and exports (issue 19): a `kill -9` at any moment never leaves a half-
written dataset or policy folder where a reader takes it for complete, and the rerun finishes the
job or starts clean (the killed process's temporary folder is removed).

CI: child processes that SIGKILL themselves at the exact moments that matter for a dataset (after
an episode, just before the rename that publishes it, between the two renames of an overwrite),
and the cleanup of dead writers' folders (evla_jax/atomic.py) that exports share.  Slow: an export
child killed just before its rename, and the real CLIs, `python -m evla_jax.sim.collect` and
`python -m evla_jax.export`, killed from outside at random moments and run again."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NAME = "evla_sim_killtest"


def child(code: str, *args, timeout=600) -> int:
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="3")
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *map(str, args)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode in (0, -signal.SIGKILL), p.stdout[-2000:] + p.stderr[-3000:]
    return p.returncode


def leftovers(folder) -> list[str]:
    return sorted(n for n in os.listdir(folder) if ".tmp-" in n)


# -- datasets -------------------------------------------------------------------------------
WRITE = """
import os, signal, sys
from evla_jax.data import write
from evla_jax.data.testing import make_fake_libero
mode, data_dir, overwrite = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
real_rename, real_add = os.rename, write.EpisodeWriter.add_episode
if mode == "episode":  # while writing: one episode in its shard, the second one coming
    def add(self, *a, **k):
        if self.num_episodes == 1:
            die()
        return real_add(self, *a, **k)
    write.EpisodeWriter.add_episode = add
elif mode == "publish":  # every shard closed, just before the rename that publishes it
    def rename(src, dst):
        if dst.endswith(os.sep + "1.0.0"):
            die()
        return real_rename(src, dst)
    os.rename = rename
elif mode == "swap":  # overwrite: the old copy moved aside, the new one not yet in place
    def rename(src, dst):
        real_rename(src, dst)
        if dst.endswith(".old"):
            die()
    os.rename = rename
make_fake_libero(data_dir, "%s", episodes=3, steps=[4, 5, 6], image_size=16, wrist=False, seed=int(overwrite),
                 overwrite=overwrite)
""" % NAME


def dataset_state(data_dir):
    """What a reader finds: the published dataset's episode count, or the error it raises."""
    from evla_jax.data.datasets import get_spec
    from evla_jax.data.rlds import RLDSDataset

    try:
        return RLDSDataset(get_spec(NAME), data_dir).num_episodes
    except FileNotFoundError as e:
        return f"absent: {e}"


@pytest.mark.parametrize("mode,overwrite", [("episode", False), ("publish", False), ("swap", True)])
def test_a_killed_dataset_write_is_never_taken_for_complete(tmp_path, mode, overwrite):
    data_dir = str(tmp_path)
    if overwrite:
        assert child(WRITE, "none", data_dir, 0) == 0 and dataset_state(data_dir) == 3
    assert child(WRITE, mode, data_dir, int(overwrite)) == -signal.SIGKILL
    found = dataset_state(data_dir)
    assert isinstance(found, str) and found.startswith("absent"), found  # no half dataset to read
    assert leftovers(data_dir)  # what the kill left, hidden beside it
    from evla_jax.recipes.pipeline import ensure_sim_dataset  # train.py's "is it there?" check

    class _C(dict):
        __getattr__ = dict.get

    calls = []
    cfg = _C(collect=_C(enabled=True, suite="real", episodes=1, image_size=16),
             data=_C(data_dir=data_dir, datasets=[(NAME, 1.0)]), seed=0)
    import evla_jax.sim.collect as collect_mod

    class _Collected(Exception):
        pass

    def fake_collect(*args, **kw):  # the collection pass ensure_sim_dataset would run
        calls.append(args)
        raise _Collected

    real_collect = collect_mod.collect
    collect_mod.collect = fake_collect
    try:
        ensure_sim_dataset(cfg, log=lambda s: None)
    except _Collected:
        pass
    finally:
        collect_mod.collect = real_collect
    assert len(calls) == 1  # train.py would collect it again, not train on the half
    assert child(WRITE, "none", data_dir, int(overwrite)) == 0  # the rerun
    assert dataset_state(data_dir) == 3 and leftovers(data_dir) == []  # complete, and started clean


# -- exports --------------------------------------------------------------------------------
EXPORT = """
import os, signal, sys
import jax, jax.numpy as jnp, numpy as np
from flax import nnx
from evla_jax import export as E
from evla_jax.models.config import get_model_config
mode, out = sys.argv[1], sys.argv[2]
cfg = get_model_config("debug")
graphdef, abstract = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
rng = np.random.default_rng(0)
state = jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(scale=0.3, size=s.shape), s.dtype)
                               if jnp.issubdtype(s.dtype, jnp.floating) else jnp.zeros(s.shape, s.dtype), abstract)
q = {"q01": [-1.0] * 7, "q99": [1.0] * 7}
stats = {"libero_spatial_no_noops": {"action": q, "proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}}
real_rename = os.rename
if mode == "publish":  # every file written and checksummed, just before the rename
    def rename(src, dst):
        if dst == os.path.abspath(out):
            os.kill(os.getpid(), signal.SIGKILL)
        return real_rename(src, dst)
    os.rename = rename
E.export_policy(graphdef, state, cfg, stats, None, out, platforms=("cpu",))
"""


@pytest.mark.slow  # two exports of the debug model in child processes: minutes on 2 cores
def test_a_killed_export_is_never_taken_for_complete(tmp_path):
    from evla_jax.export_runtime import ExportedPolicy, ExportError

    out = str(tmp_path / "policy")
    assert child(EXPORT, "publish", out) == -signal.SIGKILL
    assert not os.path.exists(out) and leftovers(tmp_path)
    with pytest.raises(ExportError, match="no manifest.json"):
        ExportedPolicy.load(out)
    assert child(EXPORT, "none", out) == 0  # the rerun
    assert leftovers(tmp_path) == []
    p = ExportedPolicy.load(out)  # verifies every checksum
    assert p.chunk_len == 8


def test_only_folders_of_dead_writers_are_removed(tmp_path):
    """evla_jax.atomic, which export_policy and EpisodeWriter call before writing: a dead
    process's temporary sibling (and its `.old`) goes, a live one's and other names stay."""
    from evla_jax import atomic

    final = str(tmp_path / "policy")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        mine = atomic.tmp_sibling(final)
        theirs = mine.replace(f"-{os.getpid()}-", f"-{dead}-")
        running = mine.replace(f"-{os.getpid()}-", f"-{live.pid}-")
        for d in (mine, theirs, theirs + ".old", running, str(tmp_path / ".other.tmp-x")):
            os.makedirs(d)
        assert sorted(atomic.remove_stale(final)) == sorted([os.path.basename(theirs),
                                                             os.path.basename(theirs) + ".old"])
        assert sorted(os.listdir(tmp_path)) == sorted(os.path.basename(d) for d in (mine, running, ".other.tmp-x"))
    finally:
        live.kill()  # the sleeper this test started
        live.wait()


# -- the real command lines, killed from outside ---------------------------------------------
def _kill_at_random(cmd, env, rng, lo, hi, watch=None):
    """Start cmd, SIGKILL it at a random moment in [lo, hi] s (or `watch()` + a random 0..hi s),
    return (killed, seconds)."""
    t0 = time.time()
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if watch is not None:
        while p.poll() is None and not watch():
            time.sleep(0.01)
        at = time.time() + rng.uniform(0, hi)
    else:
        at = t0 + rng.uniform(lo, hi)
    while p.poll() is None and time.time() < at:
        time.sleep(0.01)
    killed = p.poll() is None
    if killed:
        os.kill(p.pid, signal.SIGKILL)  # the child started here, by its id
    p.wait()
    return killed, time.time() - t0


def _env():
    return dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="3")


@pytest.mark.slow
def test_killed_collect_cli_then_rerun(tmp_path):
    """python -m evla_jax.sim.collect (one task, 2 episodes) killed at 3 random moments (one aimed
    at the dataset write: after its temporary folder appears), then run to the end."""
    rng = random.Random(19)
    data_dir = str(tmp_path / "data")
    cmd = ["nice", "-n", "15", sys.executable, "-m", "evla_jax.sim.collect", "--suite=real",
           "--tasks=pick_block_away", "--episodes=2", "--image_size=32", f"--out={data_dir}",
           f"--name={NAME}", "--num_envs=2"]
    _, full = _kill_at_random(cmd + [f"--report={tmp_path}/ref.json"], _env(), rng, 1e9, 1e9)
    ref = json.load(open(tmp_path / "ref.json"))
    import shutil

    shutil.rmtree(data_dir)
    kills = 0
    for k in range(3):
        watch = (lambda: os.path.isdir(data_dir) and bool(leftovers(data_dir))) if k == 2 else None
        killed, _ = _kill_at_random(cmd, _env(), rng, 0.2 * full, 0.95 * full, watch)
        kills += killed
        if os.path.isdir(data_dir):
            found = dataset_state(data_dir)
            assert isinstance(found, str) or found == ref["tasks"]["pick_block_away"]["success"]
    assert kills >= 2
    killed, _ = _kill_at_random(cmd, _env(), rng, 1e9, 1e9)
    assert not killed and leftovers(data_dir) == []
    assert dataset_state(data_dir) == ref["tasks"]["pick_block_away"]["success"]


@pytest.mark.slow
def test_killed_export_cli_then_rerun(tmp_path):
    """python -m evla_jax.export of a 1-step debug checkpoint, killed at 3 random moments (one after
    its temporary folder appeared), then run to the end; the result loads and verifies."""
    from evla_jax.export_runtime import ExportedPolicy, ExportError
    from evla_jax.training import trainer
    from tests.training.configs_for_tests import debug_config

    q = {"q01": [-1.0] * 7, "q99": [1.0] * 7}
    stats = {"libero_spatial_no_noops": {"action": q, "proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}}
    cfg = debug_config(str(tmp_path / "run"), steps=1, batch_size=2)
    trainer.run(cfg, statistics=stats, progress=False, log=lambda s: None)
    out = str(tmp_path / "policy")
    cmd = ["nice", "-n", "15", sys.executable, "-m", "evla_jax.export", f"--checkpoint={tmp_path}/run",
           f"--out={out}", "--platforms=cpu"]
    rng = random.Random(20)
    _, full = _kill_at_random(cmd + [f"--out={tmp_path}/ref"], _env(), rng, 1e9, 1e9)
    kills = 0
    for k in range(3):
        watch = (lambda: bool(leftovers(tmp_path))) if k == 2 else None
        killed, _ = _kill_at_random(cmd, _env(), rng, 0.2 * full, 0.95 * full, watch)
        kills += killed
        if os.path.exists(out):  # only ever a complete one
            ExportedPolicy.load(out)
        else:
            with pytest.raises(ExportError):
                ExportedPolicy.load(out)
        if os.path.exists(out):
            break
    assert kills >= 1
    if not os.path.exists(out):
        killed, _ = _kill_at_random(cmd, _env(), rng, 1e9, 1e9)
        assert not killed
    assert leftovers(tmp_path) == []
    ref, got = ExportedPolicy.load(f"{tmp_path}/ref"), ExportedPolicy.load(out)
    for a, b in zip(ref.params, got.params):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
