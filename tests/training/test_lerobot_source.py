"""train_from_config with a "lerobot:/path" entry in config.data.datasets (configs/so101.py:debug, on
the committed LeRobot v3.0 fixture) in a process where TensorFlow cannot be imported: the LeRobot
route needs no TensorFlow, trains, and saves the dataset's statistics under its spec name."""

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
from configs.so101 import get_config
from evla_jax.recipes.pipeline import train_from_config

c = get_config("debug")
c.workdir, c.train.async_save = sys.argv[1], False
out = train_from_config(c, log=print, progress=False)
print("RESULT", json.dumps({"loss": [h["loss"] for h in out["train"]["history"]],
                            "n": out["statistics"]["lerobot_v30"]["num_transitions"]}))
'''


@pytest.mark.slow
def test_lerobot_entry_trains_without_tensorflow(tmp_path):
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "run")], capture_output=True, text=True,
                         timeout=1200, cwd=str(pathlib.Path(__file__).resolve().parents[2]))
    assert run.returncode == 0, run.stderr[-3000:]
    res = json.loads(run.stdout.split("RESULT", 1)[1])
    assert len(res["loss"]) == 2 and all(0 < x < 100 for x in res["loss"])
    assert res["n"] == 20  # the fixture's 2 episodes x 10 frames
    with open(tmp_path / "run" / "dataset_statistics.json") as f:
        assert list(json.load(f)) == ["lerobot_v30"]
