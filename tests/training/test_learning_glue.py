"""The glue between collection, training and evaluation that no other test guards (issue 16):
each test here fails under one plausible one-line mutation that otherwise passes the suite.

  * the learning-rate schedule's values (warmup + cosine, step decay), read off real AdamW
    updates, against the hand formula;
  * gradient accumulation (optax.MultiSteps): K micro-steps equal one step on the whole batch;
  * every training batch gets its own augmentation key, and a restored stream continues the
    same batches and keys (TransformSource.restore), also through trainer.run's resume;
  * train_from_config turns augmentation on when config.data.augment is True;
  * the episode layouts of training collection, validation (config.seed + 100000) and the final
    evaluation (config.seed + 200000) are pairwise disjoint for every configs/sim.py variant,
    computed on the keys each path itself derives (collect.collect, sweep/rollout.episode_keys)
    with the environment replaced by a recorder (no physics runs);
  * the collector's image size is the model's for every configs/sim.py variant.
"""

from __future__ import annotations

import functools
import math
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from evla_jax.training.optimizer import OptimizerConfig, learning_rate, make_optimizer

VARIANTS = ("cpu", "gpu", "debug")


# ----------------------------------------------------------------------------- optimizer

def _adam_steps(cfg: OptimizerConfig, steps: int) -> np.ndarray:
    """The update AdamW applies at each step to a scalar with a constant gradient of 1: with
    weight decay 0 and no clipping, Adam's normalised step is lr_t * 1 / (1 + eps) = lr_t."""
    tx = make_optimizer(cfg)
    x = jnp.zeros(())
    st = tx.init(x)
    out = []
    for _ in range(steps):
        u, st = tx.update(jnp.ones(()), st, x)
        x = optax.apply_updates(x, u)
        out.append(-float(u))
    return np.asarray(out)


def test_cosine_schedule_with_warmup_matches_the_hand_formula():
    lr, W, T = 1e-2, 5, 25
    cfg = OptimizerConfig(lr=lr, schedule="cosine", warmup_steps=W, total_steps=T, grad_clip=0.0,
                          weight_decay=0.0)

    def hand(s):
        if s < W:
            return lr * s / W
        return lr * 0.5 * (1 + math.cos(math.pi * min(s - W, T - W) / (T - W)))

    steps = [0, 1, 4, 5, 6, 12, 20, 24, 25, 30]
    sched = learning_rate(cfg)
    np.testing.assert_allclose([float(sched(s)) for s in steps], [hand(s) for s in steps], rtol=1e-4, atol=1e-9)
    got = _adam_steps(cfg, 30)
    np.testing.assert_allclose(got, [hand(s) for s in range(30)], rtol=1e-4, atol=1e-9)
    assert got[W] > 0.99 * lr and got[T - 1] < 0.01 * lr  # peaks after warmup, decays to ~0


def test_step_schedule_decays_by_the_factor():
    cfg = OptimizerConfig(lr=1e-3, schedule="step", decay_steps=4, decay_factor=0.1, grad_clip=0.0)
    got = _adam_steps(cfg, 8)
    np.testing.assert_allclose(got, [1e-3] * 4 + [1e-4] * 4, rtol=1e-4)


def _quad_loss(x, A, b):
    """Mean over the batch's rows of 0.5 (a_i . x - b_i)^2."""
    return 0.5 * jnp.mean((A @ x - b) ** 2)


@pytest.mark.parametrize("K", [2, 3])
def test_gradient_accumulation_equals_one_step_on_the_whole_batch(K):
    g = np.random.default_rng(0)
    micro = [(jnp.asarray(g.normal(size=(4, 3)), jnp.float32), jnp.asarray(g.normal(size=(4,)), jnp.float32))
             for _ in range(2 * K)]
    base = dict(lr=0.05, schedule="cosine", warmup_steps=1, total_steps=4, grad_clip=0.5, weight_decay=0.01)
    acc, one = make_optimizer(OptimizerConfig(**base, grad_accum=K)), make_optimizer(OptimizerConfig(**base))
    x0 = jnp.asarray([0.3, -0.2, 0.5], jnp.float32)
    xa, sa = x0, acc.init(x0)
    xo, so = x0, one.init(x0)
    for r in range(2):  # two optimizer steps
        for k in range(K):
            A, b = micro[r * K + k]
            u, sa = acc.update(jax.grad(_quad_loss)(xa, A, b), sa, xa)
            x_before = xa
            xa = optax.apply_updates(xa, u)
            if k < K - 1:  # accumulating: the parameters do not move
                np.testing.assert_array_equal(np.asarray(xa), np.asarray(x_before))
        A = jnp.concatenate([m[0] for m in micro[r * K:(r + 1) * K]])
        b = jnp.concatenate([m[1] for m in micro[r * K:(r + 1) * K]])
        u, so = one.update(jax.grad(_quad_loss)(xo, A, b), so, xo)
        xo = optax.apply_updates(xo, u)
        np.testing.assert_allclose(np.asarray(xa), np.asarray(xo), rtol=1e-5, atol=1e-7)
    assert float(jnp.abs(xa - x0).max()) > 1e-3  # it did learn


# ----------------------------------------------------------------------------- the data stream

class _CountingLoader:
    """A loader stand-in: batch i is {"i": i}; state() / resume_from continue the count."""

    def __init__(self, resume_from=None):
        self.i = int(resume_from["i"]) if resume_from else 0

    def __next__(self):
        self.i += 1
        return {"i": self.i - 1}

    def state(self):
        return {"i": self.i}

    def close(self):
        pass


class _KeyEcho:
    """A transform stand-in: returns the batch index and the augmentation key it was given."""

    def train_batch(self, batch, rng):
        return batch["i"], tuple(np.asarray(jax.random.key_data(rng)).ravel().tolist())


def test_every_batch_gets_its_own_augmentation_key_and_resume_continues_the_stream():
    from evla_jax.recipes.pipeline import TransformSource

    full = TransformSource(_CountingLoader, _KeyEcho(), seed=3, kind="memory")
    seq = [next(full) for _ in range(5)]
    assert [i for i, _ in seq] == [0, 1, 2, 3, 4]
    assert len({k for _, k in seq}) == 5, "the same augmentation key for several batches"
    part = TransformSource(_CountingLoader, _KeyEcho(), seed=3, kind="memory")
    next(part), next(part)
    pos = part.state()
    resumed = TransformSource(_CountingLoader, _KeyEcho(), seed=3, kind="memory")
    resumed.restore(pos)
    assert [next(resumed) for _ in range(3)] == seq[2:]
    other = TransformSource(_CountingLoader, _KeyEcho(), seed=4, kind="memory")
    assert next(other)[1] != seq[0][1]  # the key depends on the seed too


def test_trainer_resume_restores_the_sources_position(tmp_path):
    """trainer.run hands the checkpoint's data position to a source it did not build."""
    from tests.training.configs_for_tests import debug_config
    from evla_jax.training import trainer

    class Src(trainer.FakeSource):
        restored = None

        def restore(self, pos):
            Src.restored = dict(pos)
            self.position = int(pos["position"])

    quiet = dict(progress=False, log=lambda s: None)
    full_cfg = debug_config(str(tmp_path / "full"), steps=3, batch_size=2)
    mcfg = trainer.model_config_from(full_cfg)
    full = trainer.run(full_cfg, source=Src(mcfg, 2, seed=0), **quiet)
    part = debug_config(str(tmp_path / "part"), steps=2, batch_size=2)
    trainer.run(part, source=Src(mcfg, 2, seed=0), **quiet)
    part.train.steps = 3
    resumed = trainer.run(part, source=Src(mcfg, 2, seed=0), **quiet)
    assert Src.restored is not None and Src.restored["position"] == 2
    assert [h["loss"] for h in resumed["history"]] == [h["loss"] for h in full["history"]][2:]


# ----------------------------------------------------------------------------- train_from_config's wiring

class _RecorderEnv:
    """Stands in for sim.cpu_env.CpuEnv: records the reset keys of every batch, runs no physics;
    every episode succeeds after 3 steps (random actions and frames of the right shapes)."""

    resets: list = []
    jitters: list = []  # start_jitter of every env built (collection passes config.collect's)
    perturbed: list = []  # per executed step: did the executed action differ from the expert's

    def __init__(self, task, num_envs, image_size=224, wrist=False, render=True, absolute=False, nthread=None,
                 start_jitter=0.0):
        self.task, self.n, self.size, self.render = task, num_envs, image_size, render
        _RecorderEnv.jitters.append(start_jitter)
        self.q_cmd = np.zeros((num_envs, 6), np.float32)
        self.rng = np.random.default_rng(num_envs)
        self.expert_state = types.SimpleNamespace(phase=np.zeros(num_envs, np.int32))  # reach-above
        self.asked = None

    def _obs(self):
        o = {"proprio": self.rng.normal(size=(self.n, 8)).astype(np.float32),
             "joint_state": np.zeros((self.n, 7), np.float32)}
        if self.render:
            o["image"] = self.rng.integers(0, 256, (self.n, self.size, self.size, 3), dtype=np.uint8)
        return o

    def reset(self, keys):
        _RecorderEnv.resets.append((self.task, np.asarray(jax.random.key_data(keys))))
        self.t, self.success = 0, np.zeros(self.n, bool)
        return self._obs()

    def expert_init(self, keys):
        pass

    def expert_action(self):
        a = self.rng.normal(0, 0.01, (self.n, 7)).astype(np.float32)
        a[:, 6] = self.rng.integers(0, 2, self.n)
        self.asked = a.copy()
        return a

    def step(self, action):
        _RecorderEnv.perturbed.append(bool((np.asarray(action) != self.asked).any()))
        self.t += 1
        self.success = np.full(self.n, self.t >= 3)
        return self._obs(), self.success.copy(), self.success.copy()

    def close(self):
        pass


def _stub_batch(backend, policy, groups, task, task_id, keys, **kw):
    """Stands in for rollout.run_batch: records the episode keys, runs nothing."""
    _RecorderEnv.resets.append((task, np.asarray(jax.random.key_data(keys))))
    n = keys.shape[0]
    K = policy.chunk_len
    from evla_jax.evaluation.rollout import BatchResult

    return BatchResult(success=np.zeros(n, bool), length=np.ones(n, int), queries=np.ones(n, int),
                       query=np.ones((1, n), bool), horizon=np.ones((1, n), np.int32),
                       mad=np.zeros((1, n, K), np.float32))


@pytest.fixture
def recorder(monkeypatch):
    from evla_jax.evaluation import rollout
    from evla_jax.sim import cpu_env

    monkeypatch.setattr(cpu_env, "CpuEnv", _RecorderEnv)
    monkeypatch.setattr(rollout, "run_batch", _stub_batch)
    _RecorderEnv.resets, _RecorderEnv.jitters, _RecorderEnv.perturbed = [], [], []
    return _RecorderEnv


def _take(recorder):
    out, recorder.resets = recorder.resets, []
    return out


@functools.lru_cache(maxsize=None)
def _layout_fn(task):
    from evla_jax.sim import layout

    return jax.jit(jax.vmap(lambda k: layout.sample_layout(jax.random.wrap_key_data(k), task).qpos0))


def _layouts(resets) -> dict:
    """{task name: set of initial configurations (qpos0 bytes: object start_xy, drawer, arm)}."""
    from evla_jax.sim import model as sim_model

    info = sim_model.scene_info()
    out: dict = {}
    for task, kd in resets:
        pad = -(-len(kd) // 64) * 64  # one compiled shape per task
        q = np.asarray(_layout_fn(task)(np.concatenate([kd, np.repeat(kd[-1:], pad - len(kd), 0)])))[:len(kd)]
        s = out.setdefault(task.name, set())
        for row in q:
            s.add(row.tobytes())
        if task.obj:  # the manipulated object's start_xy, as a separate sanity check
            a = info.free_qadr[task.obj]
            out.setdefault(task.name + "/start_xy", set()).update(r[a:a + 2].tobytes() for r in q)
    return out


def _assert_disjoint(streams: dict):
    names = list(streams)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            for task in streams[a]:
                both = streams[a][task] & streams[b].get(task, set())
                assert not both, f"{len(both)} layouts of {task} in both {a} and {b}"
    for name, s in streams.items():
        assert s, f"stream {name} produced no layouts"


def _zero_evaluate(policy_cls=None):
    from evla_jax.evaluation import evaluate
    from evla_jax.evaluation.policy import ZeroPolicy

    def evaluate_checkpoint(checkpoint_dir, suite="in_distribution", ensembler="adahorizon", episodes_per_task=10,
                            num_envs=32, seed=7, out_dir=None, step=None, **kw):
        kw.pop("videos", None), kw.pop("progress", None)
        return evaluate(ZeroPolicy(), suite, ensembler, episodes_per_task, num_envs, seed, None,
                                videos=0, progress=False, **kw)

    return evaluate_checkpoint


def _sim_config(variant, tmp_path):
    from configs.sim import get_config

    c = get_config(variant)
    c.workdir = str(tmp_path / variant)
    c.data.source = "memory"
    c.train.async_save = False
    if "val_episodes" not in c.collect:
        c.collect.val_episodes = 1
    return c


def _wire(c, monkeypatch):
    """train_from_config(c) with the recorder env, trainer.run and the final evaluation stubbed:
    returns the streams of reset keys {train, val_collect, val_closed_loop, eval} and what
    trainer.run was handed."""
    import evla_jax.evaluation as ev_pkg
    from evla_jax.evaluation import policy as ev_policy
    from evla_jax.evaluation.policy import ZeroPolicy
    from evla_jax.sim import collect
    from evla_jax.recipes import pipeline
    from evla_jax.training import trainer

    calls, streams = [], {}
    real_collect = collect.collect

    def rec_collect(tasks, episodes, sink=None, **kw):
        calls.append(kw.get("seed"))
        out = real_collect(tasks, episodes, sink, **{**kw, "progress": False, "parallel_compile": False})
        streams["train" if len(calls) == 1 else "val_collect"] = _take(_RecorderEnv)
        return out

    got = {}

    def fake_run(config, source=None, statistics=None, hooks=(), **kw):
        got.update(source=source, hooks=hooks)
        return {"history": []}

    def final_eval(*a, **kw):
        got["eval_seed"] = kw.get("seed")
        got["eval_backend"] = kw.get("backend")
        out = _zero_evaluate()(*a, **kw)
        streams["eval"] = _take(_RecorderEnv)
        return out

    monkeypatch.setattr(collect, "collect", rec_collect)
    monkeypatch.setattr(trainer, "run", fake_run)
    monkeypatch.setattr(ev_pkg, "evaluate_checkpoint", final_eval)
    real_evaluate = ev_pkg.evaluate

    def hook_evaluate(*a, **kw):  # the closed-loop hook's evaluator
        got["hook_backend"] = kw.get("backend")
        return real_evaluate(*a, **kw)

    monkeypatch.setattr(ev_pkg, "evaluate", hook_evaluate)
    monkeypatch.setattr(ev_policy, "VLAPolicy", lambda **kw: ZeroPolicy())
    pipeline.train_from_config(c, log=lambda s: None, progress=False)
    for every, name, fn in got["hooks"]:
        if name == "closed_loop":
            fn(types.SimpleNamespace(graphdef=None), types.SimpleNamespace(trainable=None, frozen=None))
            streams["val_closed_loop"] = _take(_RecorderEnv)
    got["collect_seeds"] = calls
    return streams, got


def test_train_from_config_seeds_augmentation_and_disjoint_layouts(recorder, monkeypatch, tmp_path):
    """The debug variant end to end through train_from_config's own wiring."""
    from evla_jax.recipes import pipeline

    c = _sim_config("debug", tmp_path)
    c.collect.tasks = "pick_block_away,open_drawer"
    c.train.eval_every = 1
    c.data.augment = True
    c.collect.start_jitter = 0.5
    c.collect.exec_noise = 0.02
    c.data.proprio_noise = 0.3
    streams, got = _wire(c, monkeypatch)
    assert recorder.jitters[0] == 0.5, "config.collect.start_jitter does not reach the collector's envs"
    assert any(recorder.perturbed), "config.collect.exec_noise does not reach the collector"
    assert got["source"].transform.augment is not None, "config.data.augment=True trains without augmentation"
    assert got["source"].transform.proprio_noise == 0.3, "config.data.proprio_noise does not reach the transform"
    # one collection pass on the training seed: the held-out episodes are its last ones per task
    # (collect.HoldoutSink), so they are other episodes than the trained-on ones
    assert got["collect_seeds"] == [c.seed]
    assert [name for _, name, _ in got["hooks"]] == ["val", "closed_loop"]
    assert got["eval_seed"] == pipeline.eval_seed(c)
    # the rollout path the config names reaches both evaluations (on a GPU host "auto" would be MJX,
    # which compiles once per task)
    assert c.eval.backend == "cpu" and got["eval_backend"] == "cpu" and got["hook_backend"] == "cpu"
    assert len({c.seed, pipeline.val_seed(c), pipeline.eval_seed(c)}) == 3
    assert set(streams) == {"train", "val_closed_loop", "eval"}
    _assert_disjoint({k: _layouts(v) for k, v in streams.items()})

    c2 = _sim_config("debug", tmp_path / "off")
    c2.collect.tasks = "open_drawer"
    c2.data.augment = False
    _, got2 = _wire(c2, monkeypatch)
    assert got2["source"].transform.augment is None and got2["source"].transform.proprio_noise == 0.0

    c3 = _sim_config("debug", tmp_path / "xy")
    c3.collect.tasks = "open_drawer"
    c3.data.proprio_noise = 0.1
    c3.data.proprio_noise_dims = "x,y"
    _, got3 = _wire(c3, monkeypatch)
    assert got3["source"].transform.proprio_noise == (0.1, 0.1) + (0.0,) * 6, \
        "config.data.proprio_noise_dims does not reach the transform"


@pytest.mark.parametrize("variant", VARIANTS)
def test_layouts_of_the_three_seed_streams_are_disjoint(variant, recorder, tmp_path):
    """configs/sim.py's variants at their real episode counts: the keys collect.collect and the
    evaluator derive (recorded at the env / run_batch boundary) give disjoint layouts."""
    from evla_jax.sim import collect, tasks as sim_tasks
    from evla_jax.recipes import pipeline

    c = _sim_config(variant, tmp_path)
    tasks = pipeline._collect_tasks(c)
    n = int(c.collect.get("num_envs", 16))
    streams = {}
    collect.collect(tasks, int(c.collect.episodes), None, num_envs=n, seed=int(c.seed), progress=False)
    streams["train"] = _take(recorder)
    collect.collect(tasks, max(1, int(c.collect.val_episodes)), None, num_envs=n, seed=pipeline.val_seed(c),
                    progress=False)
    streams["val_collect"] = _take(recorder)
    ev = _zero_evaluate()
    ev(None, suite=c.eval.suite, ensembler=c.eval.ensembler, episodes_per_task=int(c.train.eval_episodes),
       num_envs=int(c.eval.num_envs), seed=pipeline.val_seed(c), tasks=pipeline.eval_tasks(c))
    streams["val_closed_loop"] = _take(recorder)
    ev(None, suite=c.eval.suite, ensembler=c.eval.ensembler, episodes_per_task=int(c.eval.episodes_per_task),
       num_envs=int(c.eval.num_envs), seed=pipeline.eval_seed(c), tasks=pipeline.eval_tasks(c))
    streams["eval"] = _take(recorder)
    lay = {k: _layouts(v) for k, v in streams.items()}
    n_train = sum(len(kd) for _, kd in streams["train"])
    assert n_train >= int(c.collect.episodes) * len(tasks)
    assert set(lay["eval"]) >= {t.name for t in sim_tasks.suite(c.eval.suite) if t.name in {x.name for x in tasks}}
    _assert_disjoint(lay)


@pytest.mark.parametrize("variant", VARIANTS)
def test_collector_image_size_is_the_models(variant):
    from configs.sim import get_config
    from evla_jax.training import trainer

    c = get_config(variant)
    assert int(c.collect.image_size) == trainer.model_config_from(c).image_size


def test_a_collected_dataset_keeps_its_options_and_refuses_other_ones(monkeypatch, tmp_path):
    """ensure_sim_dataset writes what decided the episodes beside the dataset, and a later config
    asking for other episodes (here exec_noise) under the same name gets an error, not these."""
    import json

    from evla_jax.data import write
    from evla_jax.sim import collect
    from evla_jax.recipes import pipeline

    made = []

    class _Writer:  # the dataset folder appears on close, as EpisodeWriter's atomic rename makes it
        def __init__(self, data_dir, name, size, wrist=False):
            self.path = os.path.join(data_dir, name)

        def add_episode(self, steps):
            pass

        def close(self):
            os.makedirs(os.path.join(self.path, "1.0.0"))
            made.append(self.path)

        def abort(self):
            pass

    monkeypatch.setattr(write, "EpisodeWriter", _Writer)
    monkeypatch.setattr(collect, "collect", lambda *a, **k: {"tasks": {}, "seconds": 0.0})
    c = get_config_debug(tmp_path)
    pipeline.ensure_sim_dataset(c, log=lambda s: None)
    path = os.path.join(c.data.data_dir, c.data.datasets[0][0])
    assert path in made
    with open(os.path.join(path, pipeline.COLLECT_RECORD)) as fh:
        rec = json.load(fh)
    assert rec["exec_noise"] == 0.0 and rec["image_size"] == c.collect.image_size and rec["seed"] == c.seed
    made.clear()
    pipeline.ensure_sim_dataset(c, log=lambda s: None)  # the same options: reused, not collected
    assert made == []
    c.collect.exec_noise = 0.01
    with pytest.raises(ValueError, match=r"exec_noise 0\.0 there, 0\.01 in the config"):
        pipeline.ensure_sim_dataset(c, log=lambda s: None)
    c.collect.exec_noise = 0.0
    # episodes of an older expert (other labels) are refused by name too
    from evla_jax.sim import expert
    assert rec["expert"] == expert.VERSION
    with open(os.path.join(path, pipeline.COLLECT_RECORD), "w") as fh:
        json.dump(dict(rec, expert=expert.VERSION - 1), fh)
    with pytest.raises(ValueError, match=rf"expert {expert.VERSION - 1} there, {expert.VERSION} in the config"):
        pipeline.ensure_sim_dataset(c, log=lambda s: None)
    os.remove(os.path.join(path, pipeline.COLLECT_RECORD))  # a dataset from before the record: taken
    pipeline.ensure_sim_dataset(c, log=lambda s: None)
    assert made == []


def get_config_debug(tmp_path):
    from configs.sim import get_config

    c = get_config("debug")
    c.data.data_dir = str(tmp_path / "data")
    return c
