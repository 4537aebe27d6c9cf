"""collect.py end to end: a tiny RLDS dataset written through EpisodeWriter and read back by tfds,
whose observations and actions line up (replayed from the same resets, they give the same episodes)."""

import numpy as np
import pytest

from evla_jax.sim import collect, cpu_env, tasks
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
    assert set(np.unique(grip)) <= {-1.0, 1.0} and grip[0] == -1.0  # fully open (1) on approach
    assert (grip == 1.0).any()  # closed on the handle: LIBERO raw +1
    assert steps[-1]["reward"] == 1.0 and sum(s["reward"] for s in steps) == 1.0
    # state is the proprio: fingers open at the start of an episode
    np.testing.assert_allclose(steps[0]["observation"]["state"][6:], 0.035, atol=2e-3)
    _replay_lines_up(tfds, eps, seed=1, size=32)


def _replay_lines_up(tfds, eps, seed, size):
    """Observations and actions line up: the recorded episodes replayed from the same resets.
    At every step t the scripted expert, given the state recorded at t, chooses the recorded
    action t, and applying action t to state t gives the recorded state t + 1 (and image, checked
    at the first and the last step); the episode ends at the step its success latches. collect's batch 0 of task 0 runs on
    split(fold_in(fold_in(key(seed), 0), 0)) = (reset key, expert key), split again per env."""
    import jax

    task = tasks.get_task("close_drawer")
    k_reset, k_exp = jax.random.split(jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), 0), 0))
    env = cpu_env.CpuEnv(task, 2, image_size=size)
    obs = env.reset(jax.random.split(k_reset, 2))
    env.expert_init(jax.random.split(k_exp, 2))
    rec = [{k: np.stack([s["observation"][k] for s in tfds.as_numpy(ep["steps"])]) for k in ("state", "joint_state",
                                                                                            "image")}
           for ep in eps]
    for r, ep in zip(rec, eps):
        r["action"] = np.stack([s["action"] for s in tfds.as_numpy(ep["steps"])])
    # which env wrote which episode (tfds keeps no order): the reset state tells
    order = [int(np.argmin([np.abs(r["state"][0] - obs["proprio"][i]).max() for r in rec])) for i in range(2)]
    assert sorted(order) == [0, 1]
    rec = [rec[j] for j in order]
    T = max(len(r["action"]) for r in rec)
    for t in range(T):
        live = [i for i in range(2) if t < len(rec[i]["action"])]
        expert = env.expert_action()
        act = np.zeros((2, 7), np.float32)
        for i in live:
            np.testing.assert_allclose(obs["proprio"][i], rec[i]["state"][t], atol=1e-6, err_msg=f"env {i} t {t}")
            np.testing.assert_allclose(obs["joint_state"][i], rec[i]["joint_state"][t], atol=1e-6)
            if "image" in obs:
                assert np.abs(obs["image"][i].astype(int) - rec[i]["image"][t]).mean() < 4, (i, t)  # JPEG
            act[i] = rec[i]["action"][t]
            act[i, 6] = (1.0 - act[i, 6]) / 2.0  # LIBERO raw -> env gripper (1 open .. 0 closed)
            np.testing.assert_allclose(expert[i], act[i], atol=1e-6, err_msg=f"env {i} t {t}")
        # images are compared at the first and the last recorded step only (rendering is the slow part)
        env.render = any(t + 2 == len(r["action"]) for r in rec)
        obs, done, succ = env.step(act)
        for i in live:  # done exactly after the last recorded step
            assert done[i] == (t == len(rec[i]["action"]) - 1) and succ[i] == done[i], (i, t)
    env.close()


def test_collect_rejects_bad_args(tmp_path):
    with pytest.raises(SystemExit):
        collect.main(["--suite=real", "--episodes=0", "--dry_run"])
    with pytest.raises(SystemExit):
        collect.main(["--suite=real", "--episodes=1"])  # no --out


class _Spy:
    """Wraps a CpuEnv: keeps what the expert asked for (and in which phase) and what was executed."""

    def __init__(self, env):
        self.env, self.asked, self.phases, self.executed = env, [], [], []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def expert_action(self):
        self.phases.append(np.asarray(self.env.expert_state.phase).copy())
        a = self.env.expert_action()
        self.asked.append(a.copy())
        return a

    def step(self, action):
        self.executed.append(np.asarray(action).copy())
        return self.env.step(action)


def test_exec_noise_perturbs_what_is_executed_not_what_is_recorded():
    import jax

    task = tasks.get_task("pick_block_away")
    key = jax.random.key(3)
    runs = {}
    for s in (0.0, 0.01):
        spy = _Spy(cpu_env.CpuEnv(task, 8, image_size=32))
        succ, eps = collect.run_batch(spy, key, exec_noise=s)
        spy.close()
        runs[s] = (spy, succ, eps)
    clean, noisy = runs[0.0][0], runs[0.01][0]
    # exec_noise=0: executed == asked, bit for bit
    np.testing.assert_array_equal(np.stack(clean.executed), np.stack(clean.asked))
    asked, executed, phase = np.stack(noisy.asked), np.stack(noisy.executed), np.stack(noisy.phases)
    d = executed - asked
    np.testing.assert_array_equal(d[..., 2:], 0.0)  # z, rotation and gripper never perturbed
    moved = np.abs(d[..., :2]).max(-1) > 0
    noisy_phase = np.isin(phase, collect.NOISY_PHASES)
    assert not moved[~noisy_phase].any()  # never while closing or releasing (nor retreating)
    share = moved[noisy_phase].mean()
    assert abs(share - collect.EXEC_NOISE_P) < 0.12, share
    std = d[..., :2][moved].std()
    assert 0.007 < std < 0.013, std
    # the labels are the expert's own actions at the states it was in (gripper in LIBERO's sign)
    eps = runs[0.01][2]
    for i, ep in enumerate(eps):
        T = len(ep["action"])
        np.testing.assert_array_equal(ep["action"][:, :6], asked[:T, i, :6])
    # the same layouts (first frames) as without noise, then other states
    for a, b in zip(runs[0.0][2], eps):
        np.testing.assert_array_equal(a["image"][0], b["image"][0])
        np.testing.assert_array_equal(a["state"][0], b["state"][0])
    assert max(np.abs(a["state"][5] - b["state"][5]).max() for a, b in zip(runs[0.0][2], eps)) > 1e-3
    assert runs[0.01][1].mean() >= 0.75  # the expert still brings most episodes home
    with pytest.raises(ValueError, match="exec_noise"):
        collect.collect([task], 1, None, exec_noise=-0.01)


@pytest.mark.parametrize("task_name,allowed", [("pick_block_away", 0), ("stack_block_on_block2", 0),
                                               ("open_drawer", 1)])
def test_no_observation_repeats_with_another_label(task_name, allowed):
    """A policy that sees one frame can imitate the expert only if the expert's action is a
    function of what that frame shows. A timed pause breaks it: after the fingers close (within
    one control step) a still arm and a still scene look the same at every step of the pause, so
    the same observation is labelled "stay" several times and then "lift"; the conditional median
    (L1) and mode (CE) of those labels is "stay", a fixed point the learned policy never leaves
    (docs/learning.md 2.9: the policy crept up at 0.4-2.3 mm a step where the expert lifts 27).
    Checked on the recorded episodes: consecutive frames whose proprio (to 1 mm / 1 mrad, about 0.05
    in normalized units) and image (to 2 of 255) agree carry the same translation (to 2 mm) and
    gripper label; the drawers keep one held step (sim/expert.py DRAWER_CLOSE_STEPS), so one such
    pair an episode there."""
    import jax

    task = tasks.get_task(task_name)
    env = cpu_env.CpuEnv(task, 4, image_size=32)
    try:
        succ, eps = collect.run_batch(env, jax.random.key(11))
    finally:
        env.close()
    assert succ.all(), f"the expert failed {task_name} on {int((~succ).sum())} of 4 episodes"
    aliased = []
    for i, ep in enumerate(eps):
        s, img, a = ep["state"], ep["image"].astype(int), ep["action"]
        for t in range(len(a) - 1):
            same_obs = (np.abs(s[t + 1] - s[t]).max() < 1e-3) and (np.abs(img[t + 1] - img[t]).max() <= 2)
            other_label = (np.abs(a[t + 1, :3] - a[t, :3]).max() > 2e-3) or (a[t + 1, 6] != a[t, 6])
            if same_obs and other_label:
                aliased.append((i, t, a[t, [2, 6]].round(3).tolist(), a[t + 1, [2, 6]].round(3).tolist()))
    worst = max([sum(1 for e in aliased if e[0] == i) for i in range(len(eps))])
    assert worst <= allowed, (f"{task_name}: one observation, two labels (episode, step, (dz, grip) then "
                              f"(dz, grip)): {aliased}")
