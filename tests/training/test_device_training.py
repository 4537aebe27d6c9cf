"""Training from device-resident data (config.data.device_resident, data/device.py): the config's
route to a DeviceSource; trainer.device_step_fn's fused draw against the same batch built outside
(a stand-in step, no model to compile). Slow (each compiles the debug model's train step, ~30-60 s
on 2 shared cores): the first step's loss through train_from_config equals the host path's loss on
the same frames (the host loader's batch of them, the host transform, the initial weights); a dozen
steps lower the loss as the host-fed run does."""

import numpy as np
import pytest

from tests.training.test_memory_source import config_and_episodes


def test_the_flag_routes_memory_data_to_a_device_source(tmp_path, monkeypatch):
    from evla_jax.data.device import DeviceSource
    from evla_jax.recipes import pipeline
    from evla_jax.training import trainer

    c, ds, _ = config_and_episodes(tmp_path / "run")
    c.data.device_resident, c.collect.val_episodes = True, 0
    seen = {}
    monkeypatch.setattr(trainer, "run", lambda config, source=None, **kw: seen.setdefault("source", source) and {})
    monkeypatch.setattr(pipeline, "plot_learning_curve", lambda workdir: None)
    pipeline.train_from_config(c, log=lambda s: None, memory={ds.name: ds}, progress=False)
    src = seen["source"]
    assert isinstance(src, DeviceSource) and src.batch_size == c.train.batch_size
    assert src.frames.num_frames == ds.num_steps == 26 and src.arrays is None  # placed by trainer.run
    c.data.source = "rlds"
    c.data.data_dir = str(tmp_path / "none")
    c.collect.enabled = False
    import evla_jax.data as data_pkg  # the RLDS branch's statistics, without a dataset on disk

    monkeypatch.setattr(data_pkg, "load_or_compute_statistics", lambda n, d: ds.statistics(), raising=False)
    with pytest.raises(ValueError, match="source='memory'"):
        pipeline.train_from_config(c, log=lambda s: None, progress=False)


def test_fused_step_trains_on_the_batch_it_draws(tmp_path):
    """device_step_fn with a stand-in train step (the batch's image mean, normalized actions and
    token sum as 'metrics'): the same numbers as the batch built outside the step for that step."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from evla_jax.actions.tokenizer import get_tokenizer
    from evla_jax.data.device import DeviceFrames, DeviceSource
    from evla_jax.data.memory import make_memory_dataset
    from evla_jax.training import sharding as shd
    from evla_jax.training import trainer
    from evla_jax.training.state import TrainState
    from evla_jax.transforms import PolicyTransform

    c, ds, _ = config_and_episodes(tmp_path / "run")
    mcfg = trainer.model_config_from(c)
    transform = PolicyTransform.from_config(mcfg, [ds.statistics()], get_tokenizer(None))
    it = make_memory_dataset([(ds, 1.0)], batch_size=4, chunk=mcfg.chunk_len, image_size=mcfg.image_size,
                             prefetch=0)
    src = DeviceSource(DeviceFrames.from_loader(it, transform.tokenize), transform, seed=3, batch_size=4)
    it.close()

    def stand_in(state, obs, targets):
        m = {"image": obs.image.mean(), "actions": targets["actions"].sum(), "tokens": obs.tokens.sum()}
        return dataclasses.replace(state, step=state.step + 1), m

    mesh = shd.make_mesh(-1, 1)
    built = trainer.Built(mcfg, None, None, shd.replicated(mesh), mesh, None, None, stand_in)
    step = trainer.device_step_fn(built, src)
    arrays = src.place(mesh)
    state = TrainState(step=jnp.zeros((), jnp.int32), trainable={}, frozen={}, opt_state={},
                       rng=jax.random.PRNGKey(0))
    for s in range(3):
        state, m = step(state, src.advance())
        obs, tg = jax.jit(src.batch)(arrays, s)
        np.testing.assert_allclose(float(m["image"]), float(obs.image.mean()), rtol=1e-6)
        np.testing.assert_allclose(float(m["actions"]), float(tg["actions"].sum()), rtol=1e-5, atol=1e-5)
        assert int(m["tokens"]) == int(obs.tokens.sum())
    assert int(state.step) == 3 and src.position == 3 and src.advance() is arrays  # placed once


def _run(tmp_path, monkeypatch, steps, device_resident=True):
    from evla_jax.data import device
    from evla_jax.recipes.pipeline import train_from_config

    c, ds, _ = config_and_episodes(tmp_path / "run")
    c.data.device_resident, c.collect.val_episodes = device_resident, 0
    c.train.steps = c.optim.total_steps = c.train.save_every = steps
    seen = {}
    real = device.device_source

    def spy(*a, **k):
        src = real(*a, **k)
        f = src.frames.frames  # the host copies go once placed: keep which frame is which
        seen["src"], seen["frames"] = src, {k: f[k].copy() for k in ("dataset_index", "episode_id", "step")}
        return src

    monkeypatch.setattr(device, "device_source", spy)
    out = train_from_config(c, log=lambda s: None, memory={ds.name: ds}, progress=False)
    rows = [h for h in out["train"]["history"] if h.get("kind", "train") == "train"]
    return c, ds, seen, [r["loss"] for r in rows]


@pytest.mark.slow
def test_first_step_loss_equals_the_host_paths_on_the_same_frames(tmp_path, monkeypatch):
    import jax

    from evla_jax.data.memory import make_memory_dataset
    from evla_jax.training import trainer
    from evla_jax.training.loss import LossConfig
    from evla_jax.training.state import make_eval_step

    c, ds, seen, losses = _run(tmp_path, monkeypatch, steps=2)
    src, fr = seen["src"], seen["frames"]
    assert len(losses) == 2 and all(np.isfinite(losses))
    assert src.position == 2 and src.state() == {"kind": "device", "position": 2}
    idx = np.asarray(src.indices(src.arrays, 0))  # what step 0 drew
    mcfg = trainer.model_config_from(c)
    it = make_memory_dataset([(ds, 1.0)], batch_size=len(idx), chunk=mcfg.chunk_len, seed=c.seed,
                             image_size=mcfg.image_size, statistics=[ds.statistics()], prefetch=0)
    picks = [(int(fr["dataset_index"][i]), it.datasets[int(fr["dataset_index"][i])].episode(
        int(fr["episode_id"][i]), mcfg.chunk_len), int(fr["step"][i])) for i in idx]
    host = it.batch_of(picks)
    it.close()
    obs, targets = src.transform.train_batch(host, jax.random.fold_in(jax.random.PRNGKey(c.seed + 1), 0))
    built = trainer.build(c)  # the same seed: the run's initial weights
    loss_step = jax.jit(make_eval_step(built.graphdef, eos_id=mcfg.eos_id, vocab_size=mcfg.vocab_size,
                                       loss_config=LossConfig(**dict(c.loss))))
    host_loss = float(loss_step(built.state, obs, targets)["loss"])
    np.testing.assert_allclose(losses[0], host_loss, rtol=2e-5)


@pytest.mark.slow
def test_a_dozen_device_resident_steps_lower_the_loss_like_the_host_path(tmp_path, monkeypatch):
    _, _, _, dev = _run(tmp_path / "dev", monkeypatch, steps=12)
    _, _, _, host = _run(tmp_path / "host", monkeypatch, steps=12, device_resident=False)
    drop = lambda losses: losses[0] - np.mean(losses[-3:])  # noqa: E731  (6.92 -> 6.58 when written)
    assert len(dev) == len(host) == 12 and drop(dev) > 0.15 and drop(host) > 0.15, (dev, host)
    assert abs(np.mean(dev[-3:]) - np.mean(host[-3:])) < 0.3, (dev, host)
