"""collect.py end to end: a tiny RLDS dataset written through EpisodeWriter and read back by tfds."""

import numpy as np
import pytest

from evla_jax.sim import collect, tasks
from tests.require import require_modules


def test_libero_gripper_convention():
    np.testing.assert_array_equal(collect.to_libero_gripper(np.array([1.0, 0.0, 0.5])), [-1.0, 1.0, 0.0])
    # the data pipeline's LIBERO transform (clip(0,1) then 1-x) brings back 1 = open, 0 = closed
    raw = collect.to_libero_gripper(np.array([1.0, 0.0]))
    np.testing.assert_array_equal(1 - np.clip(raw, 0, 1), [1.0, 0.0])


def test_collect_writes_rlds(tmp_path):
    (tfds,) = require_modules("tensorflow_datasets", hint="pip install -e .")
    report = collect.main(["--suite=real", "--tasks=close_drawer", "--episodes=2", "--num_envs=2",
                           "--image_size=32", f"--out={tmp_path}", "--name=tiny", "--seed=1"])
    assert report["tasks"]["close_drawer"]["success"] == 2
    ds = tfds.builder_from_directory(report["dataset"]).as_dataset(split="train")
    eps = list(ds)
    assert len(eps) == 2
    steps = list(tfds.as_numpy(eps[0]["steps"]))
    T = len(steps)
    assert T > 5 and steps[0]["is_first"] and steps[-1]["is_last"] and steps[-1]["is_terminal"]
    assert not any(s["is_last"] for s in steps[:-1])
    assert steps[0]["observation"]["image"].shape == (32, 32, 3)
    assert steps[0]["observation"]["state"].shape == (8,)
    assert steps[0]["observation"]["joint_state"].shape == (7,)
    assert steps[0]["language_instruction"].decode() == tasks.get_task("close_drawer").instruction
    grip = np.array([s["action"][6] for s in steps])
    assert set(np.unique(grip)) <= {-1.0, 0.0, 1.0} and grip[0] == 0.0  # half-open (0.5) on approach
    assert (grip == 1.0).any()  # closed on the handle: LIBERO raw +1
    assert steps[-1]["reward"] == 1.0 and sum(s["reward"] for s in steps) == 1.0
    # state is the proprio: fingers open at the start of an episode
    np.testing.assert_allclose(steps[0]["observation"]["state"][6:], 0.035, atol=2e-3)


def test_collect_rejects_bad_args(tmp_path):
    with pytest.raises(SystemExit):
        collect.main(["--suite=real", "--episodes=0", "--dry_run"])
    with pytest.raises(SystemExit):
        collect.main(["--suite=real", "--episodes=1"])  # no --out
