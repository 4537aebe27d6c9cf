"""The training loop behind train.py: mesh, sharded init, jitted step, checkpoints, logging.

Everything device-specific is decided here from the config and the visible devices; the model,
loss and data code know nothing of devices. A 7B model is never materialised unsharded: its shapes
come from `nnx.eval_shape`, and param_init.py writes each parameter's shards straight into place
with one small cached program per distinct draw (a single jitted init takes minutes to compile at 7B).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.training import console, param_init
from evla_jax.training import sharding as shd
from evla_jax.checkpoints import Checkpointer, CheckpointError, abstract_with_shardings, model_config_from
from evla_jax.training.loss import LossConfig
from evla_jax.training.optimizer import OptimizerConfig, make_optimizer
from evla_jax.training.state import TrainState, make_train_step


@dataclasses.dataclass
class Built:
    model_config: Any
    graphdef: Any
    state: TrainState
    state_shardings: Any
    mesh: Any
    tx: Any
    step_fn: Callable
    train_step: Callable | None = None  # step_fn unjitted (device_step_fn fuses a batch draw into it)


def trainable_filter_for(mcfg):
    from evla_jax.models.lora import trainable_filter

    return trainable_filter(mcfg)


def build(config, mesh=None, preprocess: Callable | None = None, init_params: Callable | None = None
          ) -> Built:
    """Model, optimizer, sharded TrainState and the jitted train step.

    `init_params(trainable, frozen) -> (trainable, frozen)` may replace the random weights (import).
    """
    mcfg = model_config_from(config)
    mesh = mesh or shd.make_mesh(config.train.mesh_data, config.train.mesh_fsdp)
    tx = make_optimizer(OptimizerConfig(**dict(config.optim)))
    filt = trainable_filter_for(mcfg)
    rng = jax.random.PRNGKey(config.seed)
    init_rng, state_rng = jax.random.split(rng)

    # Per-leaf sharded init (param_init.py): the same values as a jitted `mcfg.create`, without
    # compiling one program of ~1,100 random kernels at 7B (minutes on a GPU).
    graphdef, abs_trainable, abs_frozen, draws = param_init.abstract_split(mcfg, init_rng, filt)
    abstract_state = TrainState(
        step=jax.ShapeDtypeStruct((), jnp.int32), trainable=abs_trainable, frozen=abs_frozen,
        opt_state=jax.eval_shape(tx.init, abs_trainable),
        rng=jax.ShapeDtypeStruct(state_rng.shape, state_rng.dtype))
    state_shardings = shd.shardings(abstract_state, mesh,
                                    min_size=int(config.train.get("fsdp_min_size", shd.MIN_FSDP_SIZE)))
    trainable, frozen = param_init.materialize(
        mcfg, init_rng, filt, (abs_trainable, abs_frozen), draws,
        (state_shardings.trainable, state_shardings.frozen))
    s = state_shardings
    step0, opt_state, rng0 = jax.jit(
        lambda tr: (jnp.zeros((), jnp.int32), tx.init(tr), state_rng),
        out_shardings=(s.step, s.opt_state, s.rng))(trainable)
    state = TrainState(step=step0, trainable=trainable, frozen=frozen, opt_state=opt_state, rng=rng0)
    if init_params is not None:
        # On the concrete, sharded state: imported weights land on the shardings already there
        # (never baked into the program). AdamW's moments do not depend on the values.
        trainable, frozen = init_params(state.trainable, state.frozen)
        state = dataclasses.replace(state, trainable=trainable, frozen=frozen)

    loss_cfg = LossConfig(**dict(config.loss))
    step = make_train_step(graphdef, tx, eos_id=mcfg.eos_id, vocab_size=mcfg.vocab_size,
                           loss_config=loss_cfg, preprocess=preprocess)
    step_fn = jax.jit(step, donate_argnums=(0,), out_shardings=(state_shardings, shd.replicated(mesh)))
    return Built(mcfg, graphdef, state, state_shardings, mesh, tx, step_fn, step)


def device_step_fn(built: Built, source) -> Callable:
    """step(state, arrays) -> (state, metrics): the batch drawn, gathered and transformed on the
    device (`source.batch(arrays, step)`, data/device.py) inside the jitted train step, sharded
    over the mesh's batch axes as shard_batch places a host batch; no host batch per step."""
    mesh = built.mesh

    def fused(state, arrays):
        batch = source.batch(arrays, state.step)
        batch = jax.tree_util.tree_map(
            lambda x: jax.lax.with_sharding_constraint(x, shd.batch_sharding(mesh, x.ndim)), batch)
        return built.train_step(state, *batch)

    return jax.jit(fused, donate_argnums=(0,), out_shardings=(built.state_shardings, shd.replicated(mesh)))


def _trim_metrics(path: str, start: int) -> None:
    """Keep the rows up to the step a run (re)starts from, atomically: rows past it were written by
    a run killed before its next checkpoint (the resumed run logs those steps again), and a row
    cut short by the kill does not parse."""
    if not os.path.exists(path):
        return
    keep = []
    with open(path) as f:
        for line in f:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= start:
                keep.append(line if line.endswith("\n") else line + "\n")
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        f.writelines(keep)
    os.replace(tmp, path)


def check_resumable(ckpt: Checkpointer, config) -> None:
    """Refuse to resume from a checkpoint of another model (size, overrides) before Orbax is asked
    to restore it into this run's shapes, with the two models named and the fix."""
    saved = ckpt.restore_metadata().get("config") or {}
    saved_model = saved.get("model") or {}
    want = json.loads(config.to_json_best_effort()).get("model") or {}
    fields = [k for k in ("size", "overrides") if k in saved_model and saved_model.get(k) != want.get(k)]
    if fields:
        theirs = ", ".join(f"{k} {saved_model[k]!r}" for k in fields)
        ours = ", ".join(f"{k} {want.get(k)!r}" for k in fields)
        raise CheckpointError(
            f"{ckpt.directory} holds checkpoints of another model: {theirs}; this run's config has "
            f"{ours}. Train into a "
            f"new --config.workdir, or resume with the checkpoint's model "
            f"(--config.model.size={saved_model.get('size')} and the same overrides)")


class FakeSource:
    """Synthetic batches of the model's exact input shapes (throughput runs, tests without data)."""

    def __init__(self, mcfg, batch_size: int, seed: int = 0, position: int = 0):
        from evla_jax.actions import bins

        self.mcfg, self.batch_size, self.seed, self.position = mcfg, batch_size, seed, position
        self._bins = bins

    def __iter__(self):
        return self

    def __next__(self):
        rng = np.random.default_rng([self.seed, self.position])
        self.position += 1
        obs = self.mcfg.fake_obs(self.batch_size, rng=jax.random.PRNGKey(self.position))
        k, d = self.mcfg.chunk_len, self.mcfg.action_dim
        actions = rng.uniform(-1, 1, size=(self.batch_size, k, d)).astype(np.float32)
        targets = {
            "actions": actions,
            "action_ids": np.asarray(self._bins.encode(actions, self.mcfg.vocab_size)),
            "pad_mask": np.ones((self.batch_size, k), bool),
        }
        if getattr(self.mcfg, "waypoint_head", False):
            targets["waypoint"] = rng.uniform(-1, 1, size=(self.batch_size, 3)).astype(np.float32)
        if getattr(self.mcfg, "object_head", 0):
            targets["object_pos"] = rng.uniform(-1, 1, size=(self.batch_size, self.mcfg.object_head)).astype(np.float32)
        return jax.tree_util.tree_map(np.asarray, obs), targets

    def state(self) -> dict:
        return {"kind": "fake", "seed": self.seed, "position": self.position}


METRICS_FILE = "metrics.jsonl"  # one JSON row per logged step and per hook call, in workdir


class MetricsLog:
    """Rows of metrics, appended to <workdir>/metrics.jsonl (kept across resumes) and, where
    TensorFlow imports, to TensorBoard event files in <workdir>/tensorboard."""

    def __init__(self, workdir: str, start: int = 0):
        os.makedirs(workdir, exist_ok=True)
        self.path = os.path.join(workdir, METRICS_FILE)
        self._tb = None
        self._tb_dir = os.path.join(workdir, "tensorboard")
        self.enabled = jax.process_index() == 0  # one writer of a shared workdir
        if self.enabled:
            _trim_metrics(self.path, start)

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._tb is None:
            try:  # optional: the GPU image has no TensorFlow, and TF needs the tensorboard package
                import tensorboard  # noqa: F401
                import tensorflow as tf

                self._tb = tf.summary.create_file_writer(self._tb_dir)
            except Exception:  # noqa: BLE001
                self._tb = False
        if self._tb:
            import tensorflow as tf

            with self._tb.as_default(step=int(row["step"])):
                for k, v in row.items():
                    if k != "step" and isinstance(v, (int, float)):
                        tf.summary.scalar(k, v)
            self._tb.flush()


def read_metrics(workdir: str) -> list[dict]:
    """The rows of <workdir>/metrics.jsonl (the last row per (step, kind) wins after a resume)."""
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    rows: dict = {}
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                r = json.loads(line)
                rows[(r["step"], r.get("kind", "train"))] = r
    return [rows[k] for k in sorted(rows)]


def run(config, source: Iterator | None = None, statistics: dict | None = None,
        preprocess: Callable | None = None, log: Callable[[str], None] = print,
        progress: bool = True, mesh=None, init_params: Callable | None = None,
        hooks: tuple = ()) -> dict:
    """Train for config.train.steps optimizer steps, resuming from the latest checkpoint in workdir.

    hooks: (every, name, fn) triples; fn(built, state) -> dict of floats runs after every `every`
    optimizer steps and after the last one (held-out validation, closed-loop success). Their rows
    go to history, the progress bar and <workdir>/metrics.jsonl with kind=name."""
    from tqdm.auto import tqdm

    ckpt = Checkpointer(os.path.join(config.workdir, "checkpoints"), max_to_keep=config.train.keep,
                        async_save=config.train.async_save,
                        cleanup_partial=jax.process_index() == 0)  # one host cleans the shared folder
    if ckpt.latest_step() is not None:
        check_resumable(ckpt, config)  # before building a model the checkpoint cannot fill
    built = build(config, mesh=mesh, preprocess=preprocess, init_params=init_params)
    mcfg, mesh = built.model_config, built.mesh
    accum = int(config.optim.grad_accum)
    total_micro = int(config.train.steps) * accum
    state = built.state
    data_pos = None
    if ckpt.latest_step() is not None:
        abstract = abstract_with_shardings(state, built.state_shardings)
        restored = ckpt.restore(abstract)
        state, data_pos = restored["state"], restored["data"]
        log(f"resumed from {ckpt.directory} at micro-step {int(state.step)}")
    if source is None:
        pos = data_pos.get("position", 0) if data_pos else 0
        source = FakeSource(mcfg, config.train.batch_size, seed=config.seed, position=pos)
    elif data_pos and hasattr(source, "restore"):
        source.restore(data_pos)
    step_fn = built.step_fn
    on_device = hasattr(source, "batch") and hasattr(source, "place")  # data/device.DeviceSource
    if on_device:
        step_fn = device_step_fn(built, source)
        source.place(mesh)

    def next_args():
        if on_device:
            return (source.advance(),)
        return shd.shard_batch(next(source), mesh)

    history = []
    budget_s = float(config.train.get("time_budget_s", 0) or 0)  # 0: no limit
    t_run = time.monotonic()
    start = int(state.step)
    mlog = MetricsLog(config.workdir, start)
    hook_post: dict = {}
    micro = start  # counted on the host: reading state.step would wait for every step to finish,
    # so the next batch could not be prepared while the device runs the current one
    if start >= total_micro:
        log(f"training already complete: micro-step {start} of {total_micro} in {ckpt.directory}")
    # --- the terminal side (training/console.py): Ctrl-C, the compile message, and metrics read
    # only once their step is done, so a log step never waits for the device.
    bar = None
    clock = {"t": 0.0, "n": start}
    quiet = {"t": time.perf_counter()}  # without a progress bar, a log line every 30 s instead

    def on_done(step: int, m, now: float):
        bar.update(step - bar.n)
        if m is None:
            return
        sps = (step - clock["n"]) * config.train.batch_size / max(now - clock["t"], 1e-9)
        clock["t"], clock["n"] = now, step
        row = {"step": step, **{k: float(v) for k, v in m.items()}, "samples_per_s": sps}
        history.append(row)
        mlog.write({"kind": "train", **row})
        bar.set_postfix(loss=f"{row['loss']:.3f}", ce=f"{row['ce']:.3f}", l1=f"{row['l1']:.3f}",
                        acc=f"{row['token_accuracy']:.2f}", sps=f"{sps:.1f}", **hook_post)
        if not progress and (now - quiet["t"] >= 30 or step == total_micro):
            quiet["t"] = now
            log(f"step {step}/{total_micro} loss {row['loss']:.3f} l1 {row['l1']:.4f} "
                f"acc {row['token_accuracy']:.2f} {sps:.0f} samples/s "
                f"({time.monotonic() - t_run:.0f} s)")

    inflight = console.InFlight(on_done)
    with console.CtrlC(ckpt.directory) as stop:
        while micro < total_micro:
            args = next_args()
            if bar is None:  # the first call traces and compiles; the ETA starts after it
                log("compiling the train step..." + (" (batches drawn on the device)" if on_device else ""))
                t_compile = time.perf_counter()
                state, metrics = console.first_call(step_fn, (state, *args), stop)
                log(f"compiled in {time.perf_counter() - t_compile:.0f} s")
                bar = tqdm(total=total_micro, initial=start, disable=not progress, dynamic_ncols=True,
                           desc=config.name)
                clock["t"] = time.perf_counter()
            else:
                state, metrics = step_fn(state, *args)
            micro += 1
            inflight.push(micro, metrics, log=micro % max(config.train.log_every, 1) == 0
                          or micro == total_micro)
            opt_step = micro // accum
            over = budget_s > 0 and time.monotonic() - t_run > budget_s and micro % accum == 0
            due = [h for h in hooks if micro % accum == 0 and
                   (opt_step % max(int(h[0]), 1) == 0 or micro == total_micro or over)]
            # the checkpoint first: a hook that fails (an evaluator error, say) leaves it saved
            if micro % (config.train.save_every * accum) == 0 or micro == total_micro or stop.stop or over:
                ckpt.save(micro, state, config=json.loads(config.to_json_best_effort()),
                          dataset_statistics=statistics, data_position=source.state(), force=True)
            if due:
                inflight.flush()  # the hooks read the state after this step
            for every, name, fn in due:
                t_h = time.perf_counter()
                try:
                    vals = {k: float(v) for k, v in fn(built, state).items()}
                except Exception:
                    ckpt.close()  # finish writing the checkpoint just saved, then fail
                    raise
                row = {"step": micro, "kind": name, **vals, "seconds": time.perf_counter() - t_h}
                history.append(row)
                mlog.write(row)
                hook_post.update({k.replace("val_", "v_"): f"{v:.3g}" for k, v in vals.items()
                                  if k in ("val_l1_ratio", "success")})
                if not progress:
                    log(f"{name} at step {micro} ({row['seconds']:.0f} s): "
                        + " ".join(f"{k}={v:.4g}" for k, v in vals.items()))
                clock["t"] += time.perf_counter() - t_h  # the hook's time is not training throughput
            if stop.stop:
                break
            if over:
                log(f"train.time_budget_s={budget_s:.0f} reached at micro-step {micro} of {total_micro}; "
                    f"checkpoint saved (run again to continue)")
                break
        inflight.flush()
        if bar is not None:
            bar.close()
        ckpt.close()  # waits for the last save (a second Ctrl-C meanwhile exits at once)
    if stop.interrupted:
        raise console.TrainingInterrupted(
            f"interrupted at micro-step {micro} of {total_micro}: checkpoint saved in {ckpt.directory}; "
            f"run the same command to resume")
    if stop.stop:
        log(f"stopped by SIGTERM at micro-step {micro}; checkpoint saved in {ckpt.directory}")
    elif micro == total_micro and micro > start and jax.process_index() == 0:
        rows = [r for r in history if r.get("kind", "train") == "train"]
        if rows:
            console.write_summary(config.workdir, rows[-1], total_micro)
    # --- end of the terminal side
    if int(state.step) != micro:  # the step function advances state.step by exactly one
        raise RuntimeError(f"host step counter {micro} != state.step {int(state.step)}")
    return {"history": history, "state": state, "built": built}
