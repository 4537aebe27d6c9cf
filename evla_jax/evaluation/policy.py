"""Policies the evaluator can run: a trained VLA (`load_policy`), the scripted expert, zeros.

Protocol (what evaluate()/sweep() need; `Policy` below):

  policy.bind(instructions)                     # task_ids index this list from now on
  policy(images uint8 "N H W 3", proprio "N 8", task_ids "N") -> ChunkPrediction (UNNORMALIZED)
  policy.apply(params, obs, ctx) -> ChunkPrediction     # the same, pure and jittable:
      obs = {"image": uint8 "N H W 3" | None, "wrist_image": ... | None, "proprio": "N 8"}
      ctx = {"task_id": "N" int32, "t": () int32 control step, "env": "N" int32 row in the batch}
  policy.batch_params(task, keys, backend) -> params    # per batch of episodes (arrays only, so
      a new batch never recompiles); `keys` are the batch's episode keys ("N"), backend "cpu"/"mjx"
  attributes: chunk_len, action_dim, needs_images, needs_wrist, image_size (render size wanted,
      None = any), action_mode ("delta" | "absolute"), name; cache_key: hashable, equal for two
      policies whose `apply` is the same function of (params, obs, ctx) (compiled programs are reused).

VLAPolicy runs the shared inference transform in JAX (transforms.inference_observation: the
loader's resize and the eval centre crop, BOUNDS_Q99 proprio normalization; prompts tokenized once
per bind) and unnormalizes both heads with the checkpoint's dataset statistics; load_policy builds
it through evla_jax.trained_policy, the one constructor of a trained policy.
ExpertPolicy REPLAYS the scripted expert: for each batch it first runs the expert on the same
episode keys and backend (no rendering) and records its actions; a query at step t returns the
expert's actions t .. t+K-1 as both chunks (confidence 0). Physics is deterministic, so any
evaluator that executes the chunks it is given, in order, reproduces the expert's episodes and
success exactly (tests/evaluation); an off-by-one queue does not.
This file steps no environment except inside ExpertPolicy's recording, and writes no files.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Sequence
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.actions.ensemblers import ChunkPrediction

K_DEFAULT, D_DEFAULT = 8, 7


class Policy(Protocol):
    name: str
    chunk_len: int
    action_dim: int
    needs_images: bool
    needs_wrist: bool
    image_size: int | None
    action_mode: str

    def bind(self, instructions: Sequence[str]) -> None: ...

    def batch_params(self, task, keys, backend: str) -> Any: ...

    def apply(self, params, obs: dict, ctx: dict) -> ChunkPrediction: ...

    def __call__(self, images, proprio, task_ids) -> ChunkPrediction: ...


class _HostCall:
    """`policy(images, proprio, task_ids)` through the jitted pure `apply`."""

    _jitted = None

    def __call__(self, images, proprio, task_ids) -> ChunkPrediction:
        if self._jitted is None:
            self._jitted = jax.jit(self.apply)
        proprio = jnp.asarray(proprio, jnp.float32)
        n = proprio.shape[0]
        task_ids = jnp.asarray(task_ids, jnp.int32)
        if task_ids.shape != (n,):
            raise ValueError(f"task_ids shape {task_ids.shape}: need one id per env, ({n},)")
        obs = {"image": None if images is None else jnp.asarray(images), "wrist_image": None, "proprio": proprio}
        ctx = {"task_id": task_ids, "t": jnp.int32(0), "env": jnp.arange(n, dtype=jnp.int32)}
        return self._jitted(self.batch_params(None, None, "cpu"), obs, ctx)


# ----------------------------------------------------------------------------- the blind control

def blind_permutation(task_id) -> jax.Array:
    """Row i -> the next row j (cyclically after i) of the batch with the same task id; i itself
    when no other row has it. Rows are episodes of different layouts, so row j's camera shows
    another layout of the same task (jittable; `task_id` "N" int)."""
    task_id = jnp.asarray(task_id)
    n = task_id.shape[0]
    i = jnp.arange(n)
    off = (i[None, :] - i[:, None]) % n  # off[i, j] = (j - i) mod n: how far after i row j comes
    off = jnp.where((task_id[:, None] == task_id[None, :]) & (off > 0), off, n)
    return jnp.where(off.min(axis=1) < n, jnp.argmin(off, axis=1), i)


@dataclasses.dataclass(eq=False)
class BlindPolicy(_HostCall):
    """`inner` with every camera image (and wrist image) replaced by the one another episode of the
    same task sees at the same step (blind_permutation): the proprio, the instruction and the
    episode stay its own. Run beside the seeing policy on the same episodes, the gap between the
    two success rates is how much the policy's success depends on its camera (evaluate(...,
    blind=True)). A policy that ignores its images succeeds equally in both."""

    inner: Any

    def __post_init__(self):
        for k in ("chunk_len", "action_dim", "needs_images", "needs_wrist", "image_size", "action_mode"):
            setattr(self, k, getattr(self.inner, k))
        self.name = f"{self.inner.name}+blind"
        self.cache_key = ("blind", self.inner.cache_key)
        self.statistics = getattr(self.inner, "statistics", None)

    def bind(self, instructions):
        self.inner.bind(instructions)

    def batch_params(self, task, keys, backend):
        return self.inner.batch_params(task, keys, backend)

    def apply(self, params, obs, ctx):
        perm = blind_permutation(ctx["task_id"])
        swap = lambda x: None if x is None else jnp.take(x, perm, axis=0)  # noqa: E731
        obs = dict(obs, image=swap(obs.get("image")), wrist_image=swap(obs.get("wrist_image")))
        return self.inner.apply(params, obs, ctx)


# ----------------------------------------------------------------------------- test policies

class _Blind(_HostCall):
    """A test policy: no camera, no instructions, delta actions in chunks of `chunk_len`."""

    needs_images = False
    needs_wrist = False
    image_size = None
    action_mode = "delta"

    def __init__(self, chunk_len: int = K_DEFAULT, action_dim: int = D_DEFAULT):
        self.chunk_len, self.action_dim = chunk_len, action_dim

    def bind(self, instructions):
        pass


class ZeroPolicy(_Blind):
    """Zero actions (delta: stand still, gripper closed). Its success rate must be 0%."""

    name = "zero"

    def __init__(self, chunk_len: int = K_DEFAULT, action_dim: int = D_DEFAULT):
        super().__init__(chunk_len, action_dim)
        self.cache_key = ("zero", chunk_len, action_dim)

    def batch_params(self, task, keys, backend):
        return ()

    def apply(self, params, obs, ctx):
        n = obs["proprio"].shape[0]
        z = jnp.zeros((n, self.chunk_len, self.action_dim), jnp.float32)
        return ChunkPrediction(cont=z, disc=z, confidence=z)


def expert_keys(keys):
    """The expert's own keys for a batch of episode keys (replay and reference alike)."""
    return jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)


def record_expert_cpu(task, keys):
    """Run the scripted expert on MuJoCo C (no rendering) for the episode keys.
    Returns (actions "N T 7" float32, success "N" bool, length "N" int)."""
    from evla_jax.sim import cpu_env

    n = keys.shape[0]
    env = cpu_env.CpuEnv(task, n, render=False)
    try:
        env.reset(keys)
        env.expert_init(expert_keys(keys))
        acts = np.zeros((n, task.max_steps, 7), np.float32)
        length = np.zeros(n, int)
        for t in range(task.max_steps):
            acts[:, t] = env.expert_action()
            length += ~env.done
            _, done, _ = env.step(acts[:, t])
            if done.all():
                break
        return acts, env.success.copy(), length
    finally:
        env.close()


def record_expert_mjx(task, keys):
    """The same on the MJX env (one jitted scan): the replay must run on the physics it recorded."""
    acts, succ, length = _mjx_recorder(task)(keys)
    return np.asarray(acts), np.asarray(succ), np.asarray(length)


@functools.cache
def _mjx_recorder(task):
    from evla_jax.sim import env as mjx_env

    cfg = mjx_env.EnvConfig(render=False)

    @jax.jit
    def run(keys):
        state, _ = mjx_env.reset(keys, task, cfg)
        es = mjx_env.expert_init(expert_keys(keys), state, task)

        def body(carry, _):
            state, es = carry
            a, es = mjx_env.expert_act(es, state, task)
            alive = ~state.done
            state, _, _, _ = mjx_env.step(state, a, task, cfg)
            return (state, es), (a, alive)

        (state, _), (acts, alive) = jax.lax.scan(body, (state, es), None, length=task.max_steps)
        return jnp.swapaxes(acts, 0, 1), state.success, alive.sum(0)

    return run


class ExpertPolicy(_Blind):
    """Replays the scripted expert's recorded actions (see the module docstring).
    After each batch, `last_success` / `last_length` hold the expert's own outcomes."""

    name = "expert"

    def __init__(self, chunk_len: int = K_DEFAULT, action_dim: int = D_DEFAULT):
        if action_dim != 7:
            raise ValueError(f"the scripted expert acts in 7 dims, not action_dim={action_dim}")
        super().__init__(chunk_len, action_dim)
        self.cache_key = ("expert", chunk_len)
        self.last_success = self.last_length = None

    def batch_params(self, task, keys, backend):
        if task is None:
            raise ValueError("ExpertPolicy replays recorded episodes: run it through evaluate()/sweep(), "
                             "which record the expert for each batch's episode keys")
        if backend not in ("cpu", "mjx"):
            raise ValueError(f"backend {backend!r}: use 'cpu' or 'mjx'")
        rec = record_expert_cpu if backend == "cpu" else record_expert_mjx
        acts, self.last_success, self.last_length = rec(task, keys)
        pad = np.zeros((acts.shape[0], self.chunk_len, 7), np.float32)
        return jnp.asarray(np.concatenate([acts, pad], 1))

    def apply(self, params, obs, ctx):
        idx = ctx["t"] + jnp.arange(self.chunk_len)
        chunk = params[ctx["env"]][:, jnp.clip(idx, 0, params.shape[1] - 1)]  # "N K 7"
        return ChunkPrediction(cont=chunk, disc=chunk, confidence=jnp.zeros_like(chunk))


# ----------------------------------------------------------------------------- the trained VLA

@dataclasses.dataclass(eq=False)
class VLAPolicy(_HostCall):
    """A VLA with its graphdef, weights, one dataset's statistics and the prompt tokenizer.
    `weights` is the tuple of states `nnx.merge(graphdef, *weights)` takes: (params,) of a 2-way
    split (load_policy: the serving layout) or (trainable, frozen) of training's 3-way split.
    `crop_scale` is the eval centre crop (0.9 when training used the random 0.9-area crop, 1.0
    without augmentation)."""

    model_config: Any
    graphdef: Any
    weights: Any  # tuple of nnx.States for nnx.merge(graphdef, *weights)
    statistics: Any  # evla_jax.data.statistics.DatasetStatistics
    tokenizer: Any
    crop_scale: float = 0.9
    action_mode: str = "delta"
    render_size: int | None = None
    name: str = "vla"
    run_config: Any = None  # load_policy: the training run's config (its seeds, tasks), as saved

    def __post_init__(self):
        c = self.model_config
        self.chunk_len, self.action_dim = c.chunk_len, c.action_dim
        self.needs_images, self.needs_wrist = True, bool(c.use_wrist)
        self.image_size = self.render_size or c.image_size
        self.cache_key = ("vla", c, self.graphdef, float(self.crop_scale))
        self.statistics.check(action_dim=c.action_dim)
        if self.action_mode not in ("delta", "absolute"):
            raise ValueError(f"action_mode={self.action_mode!r}: use 'delta' or 'absolute'")
        self._tokens = None
        self.bind(["do something"])

    def bind(self, instructions):
        from evla_jax.actions.tokenizer import build_tokens

        c = self.model_config
        tokens, mask, start = build_tokens(self.tokenizer, list(instructions), c.num_action_tokens, c.max_tokens,
                                          prompt=c.prompt)
        self._tokens = (jnp.asarray(tokens), jnp.asarray(mask), jnp.asarray(start))

    def batch_params(self, task, keys, backend):
        from evla_jax.transforms import statistics_arrays

        return {"weights": self.weights, "tokens": self._tokens, "stats": statistics_arrays(self.statistics)}

    def observation(self, params, obs, ctx):
        """The model's Observation from raw frames (transforms.inference_observation, in JAX)."""
        from evla_jax.transforms import inference_observation

        c = self.model_config
        tokens = tuple(x[ctx["task_id"]] for x in params["tokens"])
        return inference_observation(obs, tokens, params["stats"], image_size=c.image_size,
                                     crop_scale=self.crop_scale, use_proprio=c.use_proprio, use_wrist=c.use_wrist)

    def apply(self, params, obs, ctx):
        from flax import nnx

        o = self.observation(params, obs, ctx)
        out = nnx.merge(self.graphdef, *params["weights"]).predict(o)
        st = params["stats"]
        return ChunkPrediction.from_policy_output(out, st["a_q01"], st["a_q99"], st["a_mask"])


def load_policy(checkpoint_dir: str, step: int | None = None, dataset: str | None = None,
                render_size: int | None = None, serving_layout: str = "auto",
                serving_table: str | None = None, action_mode: str | None = None) -> VLAPolicy:
    """The VLA saved by train.py in `checkpoint_dir` (a run's workdir or its checkpoints/ folder),
    through the one trained-policy constructor (evla_jax.trained_policy.create_trained_policy:
    weights only, the dataset statistics chosen by its rule, the prompt tokenizer, the transform's
    eval crop, the dataset's action mode or `action_mode`).

    serving_layout "auto" (default) runs the layout export.py's default would serve (the rule of
    evla_jax/serving.py: the fastest measured layout within the accuracy bar, else "fused"), so what
    is evaluated is what is deployed; or name one: "fused" (LoRA merged, layers unrolled,
    projections fused), "int8" / "int4" / "fp8" (quantized decoder), "as_trained" (the training
    layout). models/inference.py:to_serving_layout builds it."""
    from evla_jax import serving
    from evla_jax.trained_policy import create_trained_policy

    serving.check_layout(serving_layout)  # before the restore: a typo fails fast
    tp = create_trained_policy(checkpoint_dir, step, dataset=dataset, action_mode=action_mode)
    tp.tokenizer, tp.statistics  # noqa: B018  (both checked before the serving layout is built)
    return from_trained(tp, render_size=render_size, serving_layout=serving_layout, serving_table=serving_table,
                        name=os.path.basename(os.path.normpath(checkpoint_dir)))


def from_trained(tp, render_size: int | None = None, serving_layout: str = "auto", serving_table: str | None = None,
                 name: str = "vla") -> VLAPolicy:
    """A VLAPolicy of a trained_policy.TrainedPolicy in `serving_layout`."""
    mcfg, graphdef, params, _, _ = tp.serving(serving_layout, serving_table)
    return VLAPolicy(model_config=mcfg, graphdef=graphdef, weights=(params,), statistics=tp.statistics,
                     tokenizer=tp.tokenizer, crop_scale=tp.crop_scale, action_mode=tp.action_mode,
                     render_size=render_size, name=name, run_config=tp.config)
