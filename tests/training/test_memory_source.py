"""train_from_config with data.source="memory": in CI, in this process (2 steps: the route from the
config to the trainer, and the statistics it saves against np.quantile of the episodes); slow, in
a process where TensorFlow cannot be imported (as on the GPU image)."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

SCRIPT = r'''
import json, os, sys
sys.modules["tensorflow"] = None  # any TensorFlow import now fails
sys.modules["tensorflow_datasets"] = None
os.environ["JAX_PLATFORMS"] = "cpu"
import numpy as np
from configs.sim import get_config
from evla_jax.data.memory import MemoryDataset
from evla_jax.recipes.pipeline import train_from_config

from tests.training.test_memory_source import config_and_episodes

c, ds, _ = config_and_episodes(sys.argv[1])
out = train_from_config(c, log=print, memory={ds.name: ds}, progress=False)
print("RESULT", json.dumps({"loss": [h["loss"] for h in out["train"]["history"] if h.get("kind", "train") == "train"],
                            "stats": out["statistics"][ds.name]["num_transitions"]}))
'''


def config_and_episodes(workdir):
    """configs/sim.py:debug trained 2 steps from 3 random in-memory episodes (26 steps)."""
    import numpy as np

    from configs.sim import get_config
    from evla_jax.data.memory import MemoryDataset

    c = get_config("debug")
    c.workdir, c.data.source, c.eval.enabled = str(workdir), "memory", False
    c.train.steps = c.optim.total_steps = c.train.save_every = 2
    c.train.log_every, c.train.async_save = 1, False
    ds = MemoryDataset(c.data.datasets[0][0], image_size=56)
    rng = np.random.default_rng(0)
    actions = []
    for t in (9, 5, 12):
        a = rng.normal(0, 0.1, (t, 7)).astype(np.float32)
        a[:, 6] = rng.choice([-1.0, 1.0], t)
        actions.append(a)
        ds.add_episode(dict(image=rng.integers(0, 256, (t, 56, 56, 3), dtype=np.uint8),
                            state=rng.normal(size=(t, 8)).astype(np.float32), action=a,
                            language_instruction="open the drawer"))
    return c, ds, np.concatenate(actions)


def test_train_from_config_memory_source_in_process(tmp_path):
    import numpy as np

    from evla_jax.recipes.pipeline import train_from_config

    c, ds, actions = config_and_episodes(tmp_path / "run")
    out = train_from_config(c, log=lambda s: None, memory={ds.name: ds}, progress=False)
    hist = [h for h in out["train"]["history"] if h.get("kind", "train") == "train"]  # not the hooks'
    assert [h["step"] for h in hist] == [1, 2] and all(np.isfinite(h["loss"]) and h["loss"] > 0 for h in hist)
    with open(tmp_path / "run" / "dataset_statistics.json") as f:
        saved = json.load(f)[ds.name]
    assert saved["num_transitions"] == 26 and saved["num_trajectories"] == 3
    # the translation / rotation deltas: plain np.quantile of what went in (the gripper is remapped)
    np.testing.assert_allclose(saved["action"]["q01"][:6], np.quantile(actions[:, :6], 0.01, axis=0), atol=1e-6)
    np.testing.assert_allclose(saved["action"]["q99"][:6], np.quantile(actions[:, :6], 0.99, axis=0), atol=1e-6)
    assert os.path.isdir(tmp_path / "run" / "checkpoints")


@pytest.mark.slow
def test_memory_source_trains_without_tensorflow(tmp_path):
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "run")], capture_output=True, text=True,
                         timeout=1200, cwd=str(pathlib.Path(__file__).resolve().parents[2]))
    assert run.returncode == 0, run.stderr[-3000:]
    res = json.loads(run.stdout.split("RESULT", 1)[1])
    assert len(res["loss"]) == 2 and all(0 < x < 100 for x in res["loss"])
    assert res["stats"] == 9 + 5 + 12
    with open(tmp_path / "run" / "dataset_statistics.json") as f:
        assert "evla_sim_real_debug" in json.load(f)
