"""Train/eval parity: for the same simulator state, the observation the evaluator hands the policy
(rollout.run_batch_cpu -> VLAPolicy.observation) is what training fed the model
(sim.collect -> data.memory.MemoryDataset -> loader -> PolicyTransform.eval_batch / train_batch).

One expert episode is collected by collect.collect at the model's image size; the evaluator
then replays its recorded actions from the same reset keys, with a policy that runs
VLAPolicy.observation on every observation it is handed and records it. Compared step by step:
the rendered pixels (uint8, exactly), the model's image (resize + eval centre crop), the raw and
normalized proprio, the instruction tokens, the statistics (through dataset_statistics.json as
load_policy reads them), the action mode, the gripper convention of the targets and the
alignment of action t (and t + k) with observation t.
A second test drives the evaluator with a proprio-following policy: an evaluator that kept
handing the policy its first observation would never reach the target.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions.ensemblers import ChunkPrediction, make_cont
from evla_jax.evaluation import control, rollout
from evla_jax.evaluation.labels import from_libero_gripper
from evla_jax.sim import collect, tasks as sim_tasks

TASK, SEED = "close_drawer", 5


class _Capture:
    """Replays recorded env actions one per step (chunk 1) and records, per step, the raw
    observation and VLAPolicy.observation's output (the Policy protocol of evaluation/policy.py)."""

    name, chunk_len, action_dim, action_mode = "capture", 1, 7, "delta"
    needs_images, needs_wrist = True, False

    def __init__(self, vla, actions):
        self.vla, self.actions = vla, np.asarray(actions, np.float32)
        self.image_size = vla.image_size
        self.cache_key = ("capture", id(self))
        self.seen: dict = {}

    def bind(self, instructions):
        self.vla.bind(instructions)

    def batch_params(self, task, keys, backend):
        pad = np.zeros((self.actions.shape[0], 1, 7), np.float32)
        return {"vla": self.vla.batch_params(task, keys, backend),
                "acts": jnp.asarray(np.concatenate([self.actions, pad], 1))}

    def _store(self, t, image, proprio, m_image, m_proprio, tokens, mask, start):
        self.seen[int(t)] = dict(image=np.array(image), proprio=np.array(proprio), m_image=np.array(m_image),
                                 m_proprio=np.array(m_proprio), tokens=np.array(tokens), mask=np.array(mask),
                                 start=np.array(start))

    def apply(self, params, obs, ctx):
        o = self.vla.observation(params["vla"], obs, ctx)
        jax.debug.callback(self._store, ctx["t"], obs["image"], obs["proprio"], o.image, o.proprio, o.tokens,
                           o.token_mask, o.action_start)
        T = params["acts"].shape[1]
        a = params["acts"][ctx["env"], jnp.minimum(ctx["t"], T - 1)][:, None]
        return ChunkPrediction(cont=a, disc=a, confidence=jnp.zeros_like(a))


def _model_config():
    from configs.sim import get_config
    from evla_jax.training import trainer

    c = get_config("debug")
    return c, dataclasses.replace(trainer.model_config_from(c), use_proprio=True)


@pytest.fixture(scope="module")
def parity(tmp_path_factory):
    from evla_jax.actions.tokenizer import get_tokenizer
    from evla_jax.data.memory import MemoryDataset, make_memory_dataset
    from evla_jax.data.statistics import load_statistics, save_statistics
    from evla_jax.evaluation.policy import VLAPolicy
    from evla_jax.transforms import PolicyTransform

    config, mcfg = _model_config()
    S = int(config.collect.image_size)
    task = sim_tasks.get_task(TASK)
    name = config.data.datasets[0][0]
    ds = MemoryDataset(name, image_size=S)
    rep = collect.collect([task], 1, ds, image_size=S, num_envs=1, seed=SEED, progress=False)
    assert rep["tasks"][TASK]["success"] == 1, rep
    raw = ds._episodes[0]
    T = len(raw["steps/action"])
    stats = ds.statistics()
    tok = get_tokenizer(config.model.get("tokenizer"))
    # the statistics as a checkpoint stores them and load_policy reads them back
    path = save_statistics([stats], str(tmp_path_factory.mktemp("parity") / "dataset_statistics.json"))
    with open(path) as f:
        restored = load_statistics(json.load(f))[name]

    it = make_memory_dataset([(ds, 1.0)], batch_size=4, chunk=mcfg.chunk_len, seed=0, image_size=mcfg.image_size,
                             shuffle=False, shuffle_buffer=1, statistics=[stats])
    frames: dict = {}
    tf_eval = PolicyTransform.from_config(mcfg, [stats], tok)  # augment on: eval crop 0.9
    tf_plain = PolicyTransform.from_config(mcfg, [stats], tok, augment=None)
    while len(frames) < T:
        b = next(it)
        ev_obs, ev_tg = tf_eval.eval_batch(b)
        tr_obs, _ = tf_plain.train_batch(b, jax.random.key(0))
        for j, t in enumerate(np.asarray(b["step"])):
            frames[int(t)] = dict(image=np.asarray(b["image"][j]), proprio=np.asarray(b["proprio"][j]),
                                  instruction=b["instruction"][j], ev_image=np.asarray(ev_obs.image[j]),
                                  tr_image=np.asarray(tr_obs.image[j]), ev_proprio=np.asarray(ev_obs.proprio[j]),
                                  tokens=np.asarray(ev_obs.tokens[j]), mask=np.asarray(ev_obs.token_mask[j]),
                                  start=np.asarray(ev_obs.action_start[j]), target=np.asarray(ev_tg["actions"][j]),
                                  pad=np.asarray(ev_tg["pad_mask"][j]))
    it.close()

    env_actions = from_libero_gripper(raw["steps/action"])
    keys = jax.random.split(jax.random.split(collect.batch_key(SEED, 0, 0))[0], 1)  # collect.run_batch's reset keys
    out = {}
    for crop in (0.9, 1.0):
        vla = VLAPolicy(model_config=mcfg, graphdef=None, weights=None, statistics=restored, tokenizer=tok,
                        crop_scale=crop, action_mode=ds.spec.action_mode)
        cap = _Capture(vla, env_actions[None])
        cap.bind([task.instruction])  # as sweep binds the suite's instructions; task_id 0
        res = rollout.run_batch_cpu(cap, [control.Group(make_cont(1, 7), 1)], task, 0, keys,
                                    render_size=cap.image_size)
        jax.effects_barrier()
        out[crop] = (cap.seen, res)
    return dict(T=T, S=S, mcfg=mcfg, frames=frames, evals=out, stats=stats, env_actions=env_actions,
                spec=ds.spec, task=task)


def test_collector_renders_at_the_model_size(parity):
    assert parity["S"] == parity["mcfg"].image_size


def test_replay_reproduces_the_episode_and_every_frame(parity):
    """Action t recorded with observation t: replaying the actions from the same reset gives the
    same observations, pixel for pixel, and the same success at the same step."""
    T, frames = parity["T"], parity["frames"]
    seen, res = parity["evals"][1.0]
    assert bool(res.success[0]) and int(res.length[0]) == T
    assert sorted(seen) == list(range(T))
    for t in range(T):
        np.testing.assert_array_equal(seen[t]["image"][0], frames[t]["image"], err_msg=f"pixels differ at step {t}")
        np.testing.assert_array_equal(seen[t]["proprio"][0], frames[t]["proprio"], err_msg=f"proprio at step {t}")
    # the images change over the episode (a frozen observation would not)
    assert np.abs(frames[0]["image"].astype(int) - frames[T - 1]["image"].astype(int)).max() > 20


@pytest.mark.parametrize("crop", [0.9, 1.0])
def test_model_inputs_equal_the_training_inputs(parity, crop):
    seen, _ = parity["evals"][crop]
    for t, f in parity["frames"].items():
        want = f["ev_image"] if crop == 0.9 else f["tr_image"]
        np.testing.assert_allclose(seen[t]["m_image"][0], want, atol=1e-6, err_msg=f"image at step {t}")
        np.testing.assert_allclose(seen[t]["m_proprio"][0], f["ev_proprio"], atol=1e-6, err_msg=f"proprio {t}")
        np.testing.assert_array_equal(seen[t]["tokens"][0], f["tokens"])
        np.testing.assert_array_equal(seen[t]["mask"][0], f["mask"])
        np.testing.assert_array_equal(seen[t]["start"][0], f["start"])
        assert f["instruction"] == parity["task"].instruction
    # the eval crop is not the identity: the two crops give different model images
    assert np.abs(parity["evals"][0.9][0][0]["m_image"] - parity["evals"][1.0][0][0]["m_image"]).max() > 0.01


def test_targets_are_the_executed_actions_in_the_evaluators_convention(parity):
    """Unnormalizing training's target for (observation t, chunk step k) gives env action t + k:
    the same delta frame (the spec's action mode is the evaluator's), BOUNDS_Q99 clipped to
    q01..q99, and the gripper in the env's 1 = open .. 0 = closed (the expert's half-open 0.5
    becomes fully open, 1 - clip(1 - 2 * 0.5, 0, 1) = 1)."""
    from evla_jax.actions.normalize import unnormalize

    assert parity["spec"].action_mode == "delta"
    st = parity["stats"].action
    acts, T = parity["env_actions"], parity["T"]
    for t, f in parity["frames"].items():
        for k in range(f["target"].shape[0]):
            src = acts[min(t + k, T - 1)]
            got = np.asarray(unnormalize(f["target"][k], st.q01, st.q99, st.mask))
            np.testing.assert_allclose(got[:6], np.clip(src[:6], st.q01[:6], st.q99[:6]), atol=1e-6)
            g = src[6]
            assert got[6] == (1.0 if g >= 0.5 else 2.0 * g) == min(1.0, 2.0 * g), (t, k, g, got[6])
            assert f["pad"][k] == (t + k < T)


class _ProprioFollow:
    """Moves the end effector toward a fixed point, proportionally to the OBSERVED error."""

    name, chunk_len, action_dim, action_mode = "follow", 1, 7, "delta"
    needs_images, needs_wrist, image_size = False, False, None
    cache_key = ("follow",)

    def __init__(self, target):
        self.target = np.asarray(target, np.float32)
        self.seen: dict = {}

    def bind(self, instructions):
        pass

    def batch_params(self, task, keys, backend):
        return jnp.asarray(self.target)

    def _store(self, t, p):
        self.seen[int(t)] = np.array(p)

    def apply(self, params, obs, ctx):
        p = obs["proprio"][:, :3]
        jax.debug.callback(self._store, ctx["t"], p)
        dp = 0.5 * (params[None] - p)
        n = p.shape[0]
        a = jnp.concatenate([dp, jnp.zeros((n, 3)), jnp.ones((n, 1))], -1)[:, None]
        return ChunkPrediction(cont=a, disc=a, confidence=jnp.zeros_like(a))


def test_cpu_evaluator_feeds_the_policy_the_current_observation():
    from evla_jax.sim import cpu_env

    task = dataclasses.replace(sim_tasks.get_task("pick_block_away"), max_steps=16)
    keys = jax.random.split(jax.random.key(3), 2)
    env = cpu_env.CpuEnv(task, 2, render=False)
    p0 = env.reset(keys)["proprio"][:, :3]
    env.close()
    target = p0[0] + np.array([0.03, 0.0, 0.04], np.float32)
    pol = _ProprioFollow(target)
    res = rollout.run_batch_cpu(pol, [control.Group(make_cont(1, 7), 2)], task, 0, keys)
    jax.effects_barrier()
    assert int(res.length[0]) == task.max_steps and sorted(pol.seen) == list(range(task.max_steps))
    first = np.linalg.norm(pol.seen[0] - target, axis=-1)
    last = np.linalg.norm(pol.seen[task.max_steps - 1] - target, axis=-1)
    assert (first > 0.04).all()
    assert (last < 0.01).all(), f"the end effector stayed {last} m from the target"
