"""restore_policy: a policy's weights from a training checkpoint written with AdamW state.

What was read is measured three ways, each checked against a full restore of the same checkpoint
(so each probe is shown to see optimizer state when it is read): the arrays TensorStore opened
(patched `tensorstore.open`), the bytes TensorStore's file driver read (its own counter) and the
bytes Orbax reports restoring (its `/jax/checkpoint/read/gbytes` scalar). The weights must equal
the saved ones bit for bit; a checkpoint written on 8 virtual devices restores on 1.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
import tensorstore as ts

from evla_jax.checkpoints import (Checkpointer, CheckpointError, abstract_with_shardings,
                                           restore_policy)
from tests.training import restore_worker as W

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _array_names(spec) -> list[str]:
    """The array paths inside the checkpoint a TensorStore spec opens (e.g. 'frozen.x.kernel.value')."""
    spec = spec.to_json() if hasattr(spec, "to_json") else spec
    out = []

    def walk(d):
        if isinstance(d, dict):
            p = d.get("path")
            if isinstance(p, str) and not p.startswith("/") and d.get("driver") == "ocdbt":
                out.append(p)
            for v in d.values():
                walk(v)

    walk(spec)
    return out


def _file_bytes_read() -> int:
    for m in ts.experimental_collect_matching_metrics("/tensorstore/kvstore/file/bytes_read"):
        return int(sum(v["value"] for v in m["values"]))
    return 0


class _Probe:
    """Arrays opened, file bytes read and Orbax's restored-bytes report, during one `with` block."""

    def __init__(self, monkeypatch):
        self.names, self.orbax_gbytes = [], []
        real = ts.open

        def spy(spec, *a, **kw):
            self.names += _array_names(spec)
            return real(spec, *a, **kw)

        monkeypatch.setattr(ts, "open", spy)

    def _listen(self, event, value, **kw):
        if event == "/jax/checkpoint/read/gbytes":
            self.orbax_gbytes.append(value)

    def __enter__(self):
        self.names.clear()
        self.orbax_gbytes.clear()
        self._b0 = _file_bytes_read()
        jax.monitoring.register_scalar_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_scalar_listener(self._listen)
        self.bytes_read = _file_bytes_read() - self._b0


@pytest.fixture(scope="module")
def full_finetune(tmp_path_factory):
    """lora_rank=0: every weight is trainable, so AdamW's mu and nu are twice the weights' size."""
    run = str(tmp_path_factory.mktemp("restore") / "run")
    return run, W.write_checkpoint(run, lora_rank=0)


def test_restore_reads_the_weights_and_no_optimizer_state(full_finetune, monkeypatch):
    run, (config, mcfg, saved, w_bytes, opt_bytes, state) = full_finetune
    assert opt_bytes > 1.9 * w_bytes  # mu + nu of every weight: reading them would show

    probe = _Probe(monkeypatch)
    with probe:
        got_cfg, graphdef, params, meta = restore_policy(run)
    partial = (list(probe.names), probe.bytes_read, list(probe.orbax_gbytes))

    # the same probes on a full restore (what the evaluator and export did before) see the optimizer
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = jax.eval_shape(lambda: state)
    abstract = abstract_with_shardings(abstract, jax.tree_util.tree_map(lambda _: dev, abstract))
    ck = Checkpointer(os.path.join(run, "checkpoints"), async_save=False)
    with probe:
        ck.restore(abstract)
    ck.close()
    full = (list(probe.names), probe.bytes_read, list(probe.orbax_gbytes))

    names, nbytes, gbytes = partial
    n_weights = len(jax.tree_util.tree_leaves((state.trainable, state.frozen)))
    assert len(names) == len(set(names)) == n_weights
    assert all(n.startswith(("trainable.", "frozen.")) for n in names), sorted(names)[:5]
    assert any(n.startswith("opt_state.") for n in full[0]) and len(full[0]) > 2 * n_weights
    # bytes off the disk: the weights (random values: zstd saves ~5%) plus the OCDBT index, far from
    # the weights + moments that a full restore reads
    assert 0.8 * w_bytes <= nbytes < w_bytes + 0.25 * opt_bytes, (nbytes, w_bytes, opt_bytes)
    assert full[1] > 0.8 * (w_bytes + opt_bytes), (full[1], w_bytes, opt_bytes)
    # Orbax's own accounting of the restored tree
    assert gbytes and gbytes[-1] * 2**30 == pytest.approx(w_bytes, rel=1e-9)
    assert full[2][-1] * 2**30 >= w_bytes + opt_bytes

    # bit for bit, every weight, in restore_policy's 2-way split; the config and metadata as saved
    got = W.flat_by_path(params)
    assert sorted(got) == sorted(saved)
    for k, want in saved.items():
        assert got[k].dtype == want.dtype and got[k].shape == want.shape, k
        assert got[k].tobytes() == want.tobytes(), k
    assert got_cfg == mcfg and got_cfg.lora_rank == 0
    assert meta["step"] == W.STEP and meta["directory"] == os.path.join(run, "checkpoints")
    assert meta["dataset_statistics"] == W.stats_json() and meta["config"]["model"]["size"] == "debug"
    from flax import nnx

    model = nnx.merge(graphdef, params)
    assert W.flat_by_path(nnx.state(model)).keys() == saved.keys()


def test_restore_places_weights_where_asked(full_finetune):
    run, _ = full_finetune
    dev = jax.devices()[0]
    mesh = jax.sharding.Mesh(np.array([dev]), ("x",))
    seen = []

    def per_leaf(path, x):
        seen.append(path)
        return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    _, _, params, _ = restore_policy(run, sharding=per_leaf)
    leaves = jax.tree_util.tree_leaves(params)
    assert len(seen) == len(leaves) and ("language_model", "embed_tokens", "value") in seen
    assert all(isinstance(x.sharding, jax.sharding.NamedSharding) and x.sharding.mesh == mesh for x in leaves)
    _, _, params, _ = restore_policy(run, sharding=mesh)
    assert all(x.sharding.is_fully_replicated for x in jax.tree_util.tree_leaves(params))
    with pytest.raises(TypeError, match="sharding="):
        restore_policy(run, sharding="gpu")


def test_bad_checkpoints_raise_clear_errors(full_finetune, tmp_path):
    run, _ = full_finetune
    with pytest.raises(FileNotFoundError, match="not a folder"):
        restore_policy(str(tmp_path / "nothing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no checkpoint in"):
        restore_policy(str(tmp_path / "empty"))
    with pytest.raises(CheckpointError, match=r"no step 99 .* steps there: \[3\]"):
        restore_policy(run, step=99)
    # a config that no longer describes the saved weights (here: one without the proprio token)
    import shutil

    other = tmp_path / "other"
    shutil.copytree(run, other)
    W.write_checkpoint(str(tmp_path / "with_proprio"), lora_rank=0, use_proprio=True)
    src = os.path.join(tmp_path, "with_proprio", "checkpoints", str(W.STEP))
    dst = os.path.join(other, "checkpoints", str(W.STEP))
    shutil.rmtree(os.path.join(dst, "state"))
    shutil.copytree(os.path.join(src, "state"), os.path.join(dst, "state"))
    with pytest.raises(CheckpointError, match="holds .* weights the model lacks .*proprio_projector"):
        restore_policy(str(other))


def test_checkpoint_written_on_8_devices_restores_on_1(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu",
               PYTHONPATH=ROOT, EVLA_TEST_JAX_CACHE="/tmp/evla_jax_test_cache_8dev")
    p = subprocess.run([sys.executable, "-m", "tests.training.restore_worker", str(tmp_path)], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr[-4000:]
    res = json.loads([line for line in p.stdout.splitlines() if line.startswith("RESULT")][-1][len("RESULT"):])
    # it really was sharded over 8 devices (weights and AdamW moments), and restored onto 8 again
    assert res["saved_split_frozen"] > 0 and res["saved_split_opt"] > 0 and res["restored_split"] > 0
    assert res["same_keys"] and res["bit_equal"] and res["step"] == W.STEP

    assert jax.device_count() == 1
    saved = dict(np.load(tmp_path / "saved.npz"))
    cfg, graphdef, params, meta = restore_policy(str(tmp_path / "run"))
    got = W.flat_by_path(params)
    assert sorted(got) == sorted(saved)
    for k, want in saved.items():
        assert got[k].dtype == want.dtype and got[k].tobytes() == want.tobytes(), k
    assert all(x.sharding.device_set == {jax.devices()[0]} for x in jax.tree_util.tree_leaves(params))
