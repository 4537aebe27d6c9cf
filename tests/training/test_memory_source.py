"""train_from_config with data.source="memory" in a process where TensorFlow cannot be imported
(as on the GPU image): the config route trains from in-memory episodes and saves statistics."""

import json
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
from evla_jax.training.pipeline import train_from_config

c = get_config("debug")
c.workdir, c.data.source, c.eval.enabled = sys.argv[1], "memory", False
c.train.steps = c.optim.total_steps = c.train.save_every = 2
c.train.log_every, c.train.async_save = 1, False
ds = MemoryDataset(c.data.datasets[0][0], image_size=56)
rng = np.random.default_rng(0)
for t in (9, 5, 12):
    a = rng.normal(0, 0.1, (t, 7)).astype(np.float32)
    a[:, 6] = rng.choice([-1.0, 1.0], t)
    ds.add_episode(dict(image=rng.integers(0, 256, (t, 56, 56, 3), dtype=np.uint8),
                        state=rng.normal(size=(t, 8)).astype(np.float32), action=a,
                        language_instruction="open the drawer"))
out = train_from_config(c, log=print, memory={ds.name: ds}, progress=False)
print("RESULT", json.dumps({"loss": [h["loss"] for h in out["train"]["history"]],
                            "stats": out["statistics"][ds.name]["num_transitions"]}))
'''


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
