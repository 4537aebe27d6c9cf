"""Collect scripted-expert demonstrations into an RLDS dataset (LIBERO's layout), on MuJoCo C
(`collect`) or on MJX (`collect_mjx`, accelerators: ONE compiled program for every task, batches
mixing tasks, the TaskSpec an argument); both hand episodes to any sink with add_episode
(data.memory.MemoryDataset keeps them in RAM); `run_batch_mjx(..., device_arrays=True)` keeps a
batch's frames on the device.

  python -m evla_jax.sim.collect --suite=real --episodes=100 --out=DIR [--image_size=224]
      [--tasks=pick_block_away,open_drawer] [--num_envs=16] [--wrist] [--action_mode=delta]
      [--seed=0] [--name=evla_sim_real] [--record_object] [--dry_run --report=FILE.json]

Episodes run in batches of num_envs per task; only successful episodes are written (reported per
task). The stored action's gripper is LIBERO's RAW convention (-1 open .. +1 close), so the data
pipeline's LIBERO gripper transform (clip(0,1) then 1-x) applies unchanged; `state` is the
per-step proprio (eef xyz, ZYX euler, two fingers) and `joint_state` the 6 joints + gripper.
--dry_run renders and writes nothing: it measures the expert's success rate per task.
Nothing here defines tasks or physics; it only drives cpu_env + expert.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

if __name__ == "__main__":  # run as `python -m evla_jax.sim.collect`: quiet start-up first
    from evla_jax import cli

    cli.quiet()

import jax  # noqa: E402
import numpy as np

from evla_jax.sim import cpu_env, expert as sim_expert, kinematics, tasks as sim_tasks

# exec_noise (DART-style, Laskey et al. 2017): the phases whose executed moves are perturbed (the
# approach and the carry; never the grasp or the release) and the share of their steps perturbed
NOISY_PHASES = (sim_expert.REACH_ABOVE, sim_expert.DESCEND, sim_expert.CARRY, sim_expert.PLACE)
EXEC_NOISE_P = 0.5


def to_libero_gripper(g):
    """Env gripper (1 open .. 0 closed) -> LIBERO RAW (-1 open .. +1 close)."""
    return 1.0 - 2.0 * np.asarray(g, np.float32)


_to_abs = jax.jit(jax.vmap(kinematics.delta_to_absolute))


def batch_key(seed: int, task_index: int, batch: int):
    """The key of batch `batch` of task `task_index` (its index in collect's `tasks`); run_batch
    splits it into the reset and expert keys."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), task_index), batch)


def run_batch(env: cpu_env.CpuEnv, key, action_mode: str = "delta", record: bool = True,
              exec_noise: float = 0.0, record_object: bool = False):
    """Run one batch of expert episodes; returns (success [N], episodes: list of step dicts or None).

    exec_noise: 0 executes the expert's actions as recorded. s > 0 (metres) perturbs what is
    EXECUTED, not what is recorded: on EXEC_NOISE_P of the steps of the approach and the carry
    (NOISY_PHASES), N(0, s^2) is added to the x and y move, so the arm drifts off the expert's path
    and the expert's next actions, recorded as the labels, bring it back (DART-style recovery data:
    states beside the object, labelled with the move toward it). The noise has its own key
    (fold_in(key, 1)): the layouts and the expert's parameters are those of exec_noise=0.
    record_object: also record `object_pos` [T, 6] (sim/object_state.py: the manipulated object's
    position and its target, base frame) of the state each recorded image shows; training only, it
    draws no random numbers, so the episodes are those of record_object=False."""
    if exec_noise < 0:
        raise ValueError(f"exec_noise={exec_noise}: use 0 (execute the expert's actions) or a std in metres")
    k_reset, k_exp = jax.random.split(key)
    rng = (np.random.default_rng(np.asarray(jax.random.key_data(jax.random.fold_in(key, 1))).ravel())
           if exec_noise > 0 else None)
    n, task = env.n, env.task
    obs = env.reset(jax.random.split(k_reset, n))
    env.expert_init(jax.random.split(k_exp, n))
    buf = {k: [] for k in ("image", "wrist_image", "state", "joint_state", "action", "object_pos")}
    alive = np.ones(n, bool)
    length = np.zeros(n, int)
    for _ in range(task.max_steps):
        q_cmd = env.q_cmd.copy()
        phase = np.asarray(env.expert_state.phase) if rng is not None else None  # the action's phase
        a = env.expert_action()
        if record:
            stored = np.array(_to_abs(q_cmd, a)) if action_mode == "absolute" else a.copy()
            stored[:, 6] = to_libero_gripper(a[:, 6])
            buf["action"].append(stored)
            buf["state"].append(obs["proprio"])
            buf["joint_state"].append(obs["joint_state"])
            if "image" in obs:
                buf["image"].append(obs["image"])
            if "wrist_image" in obs:
                buf["wrist_image"].append(obs["wrist_image"])
            if record_object:  # the state `obs` (and its image) was observed in: no step since
                buf["object_pos"].append(env.object_position())
        length += alive
        if rng is not None:
            on = np.isin(phase, NOISY_PHASES) & (rng.random(n) < EXEC_NOISE_P)
            a = a.copy()
            a[:, :2] += on[:, None] * rng.normal(0.0, exec_noise, (n, 2)).astype(np.float32)
        obs, done, _ = env.step(a)
        alive = ~done
        if done.all():
            break
    succ = env.success.copy()
    if not record:
        return succ, None
    episodes = []
    for i in range(n):
        T = int(length[i])
        ep = {k: np.stack([x[i] for x in v[:T]]) for k, v in buf.items() if v}
        last = np.arange(T) == T - 1
        ep.update(reward=(last & succ[i]).astype(np.float32), discount=np.ones(T, np.float32),
                  is_first=np.arange(T) == 0, is_last=last, is_terminal=last & succ[i],
                  language_instruction=task.instruction)
        episodes.append(ep)
    return succ, episodes


class HoldoutSink:
    """A collection sink that keeps the first `train_per_task` successful episodes of every task
    (by instruction) for `train` and hands the rest to `holdout`: one collect() call, one set of
    compiled programs, and the held-out episodes are never trained on. Both sinks need add_episode."""

    def __init__(self, train, holdout, train_per_task: int):
        if train_per_task < 1:
            raise ValueError(f"train_per_task={train_per_task}: need at least 1")
        self.train, self.holdout, self.train_per_task = train, holdout, int(train_per_task)
        self.counts: dict = {}

    def add_episode(self, steps: dict, file_path=None) -> None:
        key = str(steps["language_instruction"])
        k = self.counts.get(key, 0)
        self.counts[key] = k + 1
        (self.train if k < self.train_per_task else self.holdout).add_episode(steps)


def precompile(tasks, num_envs: int, workers: int | None = None) -> float:
    """Compile every task's jitted env and expert programs for batches of `num_envs`, in parallel
    threads (XLA compiles outside the GIL). They are per task (a Task is static under jit), so a
    12-task suite otherwise compiles 12 x 4 small programs one after the other. The renderer is
    not among them (one program for every task). Returns the seconds it took."""
    import concurrent.futures as cf

    def one(task):
        env = cpu_env.CpuEnv(task, num_envs, render=False, nthread=1)
        try:
            keys = jax.random.split(jax.random.key(0), num_envs)
            env.reset(keys)
            env.expert_init(keys)
            env.step(env.expert_action())
        finally:
            env.close()

    t0 = time.monotonic()
    tasks = tuple(tasks)
    with cf.ThreadPoolExecutor(max_workers=max(1, min(len(tasks), workers or os.cpu_count() or 1))) as ex:
        list(ex.map(one, tasks))
    return time.monotonic() - t0


def collect(tasks, episodes: int, sink=None, *, image_size: int = 224, wrist: bool = False,
            num_envs: int = 16, action_mode: str = "delta", seed: int = 0, order: str = "task",
            budget_s: float | None = None, nthread: int | None = None, progress: bool = True,
            parallel_compile: bool = False, log=None, pad_batches: bool = False,
            start_jitter: float = 0.0, exec_noise: float = 0.0, record_object: bool = False) -> dict:
    """Run the scripted expert for `episodes` episodes of each task, in batches of num_envs, and
    hand every successful episode to `sink.add_episode(steps)` (an EpisodeWriter, a
    data.memory.MemoryDataset; None: a dry run, nothing rendered).

    Batch b of task i (its index in `tasks`) runs on the key fold_in(fold_in(key(seed), i), b),
    whatever the order, so the same arguments give the same episodes.
    order: "task" (every batch of a task, then the next task) or "round" (one batch of every task
    per round). budget_s (order "round" only): a new round starts only while the last round's
    time still fits in the budget, so every task keeps the same number of episodes.
    parallel_compile: compile every task's programs first, in parallel (`precompile`).
    pad_batches: run batches of num_envs even when fewer episodes are wanted (the extra ones are
    dropped), so programs compiled for that batch size are reused instead of compiling new ones.
    start_jitter: 0 starts the arm at the layout's pose; s > 0 moves the start pose by up to s x
    cpu_env.START_JITTER_RAD per joint (the gripper up to ~6 cm sideways at 1), so the arm's pose
    at a step does not give away where the expert is heading (docs/learning.md 2.5).
    exec_noise: the std (m) of the perturbation of the executed x/y moves (run_batch); 0: none.
    record_object: each episode also holds `object_pos` [T, 6] (run_batch; training only).
    Returns {"tasks": {name: {"success", "episodes", "rate"}}, "rounds" (batches every task had),
    "seconds", "compile_s" (of precompile), "steps" (of the episodes given to the sink)}.
    """
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes={episodes}, num_envs={num_envs}: both must be >= 1")
    if exec_noise < 0:
        raise ValueError(f"exec_noise={exec_noise}: use 0 (execute the expert's actions) or a std in metres")
    if order not in ("task", "round"):
        raise ValueError(f"order={order!r}: use 'task' or 'round'")
    if budget_s is not None and order != "round":
        raise ValueError("budget_s needs order='round' (a budget cut mid-task would unbalance the tasks)")
    tasks = tuple(tasks)
    n = num_envs if pad_batches else min(num_envs, episodes)
    batches = -(-episodes // n)
    plan = ([(ti, b) for ti in range(len(tasks)) for b in range(batches)] if order == "task"
            else [(ti, b) for b in range(batches) for ti in range(len(tasks))])
    from tqdm import tqdm

    t0 = time.monotonic()  # the budget counts the compiles too
    compile_s = precompile(tasks, n) if parallel_compile and len(tasks) > 1 else 0.0
    if log and compile_s:
        log(f"collect: compiled the programs of {len(tasks)} tasks in parallel in {compile_s:.1f}s")
    bar = tqdm(total=episodes * len(tasks), unit="ep", file=sys.stderr, disable=not progress)
    ok, tried, steps = [0] * len(tasks), [0] * len(tasks), 0
    envs: dict = {}
    round_t0 = time.monotonic()
    last_round = 0.0
    rounds = 0
    try:
        for ti, b in plan:
            if order == "round" and ti == 0:
                if b > 0:
                    last_round = time.monotonic() - round_t0
                    if log:
                        log(f"collect: round {b} done in {last_round:.1f}s, {sum(ok)} episodes so far")
                    if budget_s is not None and time.monotonic() - t0 + last_round > budget_s:
                        break
                round_t0 = time.monotonic()
            task = tasks[ti]
            if ti not in envs:
                envs[ti] = cpu_env.CpuEnv(task, n, image_size=image_size, wrist=wrist, render=sink is not None,
                                          absolute=False, nthread=nthread, start_jitter=start_jitter)
            key = batch_key(seed, ti, b)
            succ, eps = run_batch(envs[ti], key, action_mode, record=sink is not None, exec_noise=exec_noise,
                                  record_object=record_object)
            take = min(n, episodes - tried[ti])
            ok[ti] += int(succ[:take].sum())
            tried[ti] += take
            if sink is not None:
                for i in range(take):
                    if succ[i]:
                        sink.add_episode(eps[i])
                        steps += len(eps[i]["action"])
            if order == "task" and b == batches - 1:
                envs.pop(ti).close()
            rounds = b + 1 if ti == len(tasks) - 1 else rounds  # batches every task has had
            bar.update(take)
            bar.set_postfix(task=task.name, success=f"{ok[ti]}/{tried[ti]}")
    finally:
        for env in envs.values():
            env.close()
        bar.close()
    report = {"tasks": {t.name: {"success": ok[i], "episodes": tried[i], "rate": ok[i] / max(tried[i], 1)}
                        for i, t in enumerate(tasks) if tried[i]},
              "rounds": rounds, "seconds": round(time.monotonic() - t0, 1), "compile_s": round(compile_s, 1),
              "steps": steps}
    return report


# ---------------------------------------------------------------- the MJX path (accelerators)

MJX_STEPS = 130  # the longest episode of any task (evaluation.rollout.MAX_STEPS): one program for all


def _mjx_collector(cfg, steps: int, record_object: bool = False):
    """ONE jitted expert rollout for every task and mix of tasks at (N, cfg): the TaskSpec [N] is an
    argument. Returns device arrays over `steps`: image [T,N,H,W,3] (cfg.render), state / joint_state,
    stored action (delta, LIBERO gripper), alive [T,N] (the step is part of its episode), success [N];
    object_pos [T,N,6] with record_object (sim/object_state.py, the state the image shows)."""
    from evla_jax.sim import env as mjx_env, object_state

    key = (cfg, int(steps), bool(record_object))
    if key not in _MJX_COLLECTORS:
        def _collect_program(k_reset, k_exp, spec):
            state, obs = mjx_env.reset(k_reset, spec, cfg)
            es = mjx_env.expert_init(k_exp, state)

            def body(carry, _):
                state, es, obs = carry
                a, es = mjx_env.expert_act(es, state)
                alive = ~state.done
                stored = a.at[:, 6].set(1.0 - 2.0 * a[:, 6])  # LIBERO's raw gripper (to_libero_gripper)
                rec = {"state": obs["proprio"], "joint_state": obs["joint_state"], "action": stored, "alive": alive}
                if cfg.render:
                    rec["image"] = obs["image"]
                if record_object:
                    rec["object_pos"] = jax.vmap(object_state.object_position)(state.task, state.layout,
                                                                               state.data.qpos)
                state, obs, _, _ = mjx_env.step(state, a, None, cfg)
                return (state, es, obs), rec

            (state, _, _), rec = jax.lax.scan(body, (state, es, obs), None, length=steps)
            return rec, state.success

        _MJX_COLLECTORS[key] = jax.jit(_collect_program)
    return _MJX_COLLECTORS[key]


_MJX_COLLECTORS: dict = {}


def run_batch_mjx(tasks, key, image_size: int = 64, render: bool = True, device_arrays: bool = False,
                  record_object: bool = False):
    """One batch of expert episodes on MJX, env i running tasks[i] (a batch may mix tasks and
    suites: one compiled program). Returns (success [N] numpy, record): the record's arrays are
    over [T, N] (T = MJX_STEPS), `alive` marks each episode's steps; device arrays when
    device_arrays (training from device-resident data), else numpy."""
    from evla_jax import jax_cache
    from evla_jax.sim import env as mjx_env

    jax_cache.enable()
    n = len(tasks)
    spec = sim_tasks.stack_specs(list(tasks))
    steps = max(MJX_STEPS, max(t.max_steps for t in tasks))
    cfg = mjx_env.EnvConfig(image_size=image_size, render=render)
    k_reset, k_exp = jax.random.split(key)
    rec, succ = _mjx_collector(cfg, steps, record_object)(jax.random.split(k_reset, n), jax.random.split(k_exp, n), spec)
    if device_arrays:
        return np.asarray(succ), rec
    return np.asarray(succ), jax.device_get(rec)


def episodes_of(tasks, success, rec) -> list:
    """The successful episodes of a run_batch_mjx record (numpy), as collect's sinks take them."""
    out = []
    alive = np.asarray(rec["alive"])
    for i, task in enumerate(tasks):
        if not success[i]:
            continue
        T = int(alive[:, i].sum())
        ep = {k: np.asarray(v[:T, i]) for k, v in rec.items() if k != "alive"}
        last = np.arange(T) == T - 1
        ep.update(reward=last.astype(np.float32), discount=np.ones(T, np.float32), is_first=np.arange(T) == 0,
                  is_last=last, is_terminal=last, language_instruction=task.instruction)
        out.append(ep)
    return out


def collect_mjx(tasks, episodes: int, sink=None, *, image_size: int = 64, num_envs: int = 1024, seed: int = 0,
                budget_s: float | None = None, log=None, record_object: bool = False) -> dict:
    """collect() on MJX (accelerators): batches of num_envs envs cycling over `tasks` (every batch
    mixes them; one compiled program), until every task had `episodes` attempts or the budget is
    spent (checked between batches; the first always runs). Successful episodes go to
    sink.add_episode. Batch b runs on key fold_in(key(seed), b); record_object as collect(). Returns
    collect()'s report."""
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes={episodes}, num_envs={num_envs}: both must be >= 1")
    tasks = tuple(tasks)
    t0 = time.monotonic()
    per = {t.name if sum(u.name == t.name for u in tasks) == 1 else f"{t.suite}/{t.name}": [0, 0] for t in tasks}
    names = list(per)
    need = episodes * len(tasks)
    b, done, steps, last = 0, 0, 0, 0.0
    while done < need:
        if b and budget_s is not None and time.monotonic() - t0 + last > budget_s:
            break
        tb = time.monotonic()
        idx = [(done + i) % len(tasks) for i in range(min(num_envs, need - done))]
        idx += [idx[i % len(idx)] for i in range(num_envs - len(idx))]  # pad: one program per num_envs
        batch = [tasks[i] for i in idx]
        take = min(num_envs, need - done)
        succ, rec = run_batch_mjx(batch, jax.random.fold_in(jax.random.key(seed), b), image_size,
                                  render=sink is not None, record_object=record_object)
        for i in range(take):
            per[names[idx[i]]][0] += int(succ[i])
            per[names[idx[i]]][1] += 1
        if sink is not None:
            for ep in episodes_of(batch[:take], succ[:take], {k: v[:, :take] for k, v in rec.items()}):
                sink.add_episode(ep)
                steps += len(ep["action"])
        done += take
        b += 1
        last = time.monotonic() - tb
        if log:
            log(f"collect_mjx: batch {b} ({take} episodes) in {last:.1f}s, {int(succ[:take].sum())} succeeded")
    return {"tasks": {k: {"success": s, "episodes": e, "rate": s / max(e, 1)} for k, (s, e) in per.items() if e},
            "rounds": done // max(len(tasks), 1), "seconds": round(time.monotonic() - t0, 1), "compile_s": 0.0,
            "steps": steps, "batches": b, "backend": "mjx"}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="real", choices=sim_tasks.SUITES)
    ap.add_argument("--tasks", default="", help="comma-separated task names of the suite (default: all)")
    ap.add_argument("--episodes", type=int, default=100, help="episodes attempted per task")
    ap.add_argument("--out", default="", help="data_dir of the dataset (required unless --dry_run)")
    ap.add_argument("--name", default="", help="dataset name (default evla_sim_<suite>)")
    ap.add_argument("--image_size", type=int, default=224)
    ap.add_argument("--wrist", action="store_true")
    ap.add_argument("--num_envs", type=int, default=16)
    ap.add_argument("--action_mode", default="delta", choices=("delta", "absolute"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--exec_noise", type=float, default=0.0,
                    help="std (m) of the perturbation of the executed x/y moves (recovery data; 0: none)")
    ap.add_argument("--record_object", action="store_true",
                    help="also store each frame's object_pos (the manipulated object and its target, base frame; "
                         "the training-only target of train.aux_object_weight)")
    ap.add_argument("--dry_run", action="store_true", help="measure success only: no images, no dataset")
    ap.add_argument("--report", default="", help="write per-task success rates to this JSON file")
    ap.add_argument("--debug", action="store_true", help="tracebacks instead of one-line errors (or EVLA_DEBUG=1)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes={args.episodes}: need at least 1")
    if not args.dry_run and not args.out:
        ap.error("--out=DIR is required (or pass --dry_run)")
    tasks = sim_tasks.suite(args.suite)
    if args.tasks:
        names = args.tasks.split(",")
        tasks = tuple(sim_tasks.get_task(f"{args.suite}/{n}") for n in names)
    writer = None
    if not args.dry_run:
        from evla_jax.data.write import EpisodeWriter
        writer = EpisodeWriter(args.out, args.name or f"evla_sim_{args.suite}", args.image_size, wrist=args.wrist,
                               object_pos=args.record_object)
    report = {"suite": args.suite, "episodes_per_task": args.episodes, "seed": args.seed}
    try:
        done = collect(tasks, args.episodes, writer, image_size=args.image_size, wrist=args.wrist,
                       num_envs=args.num_envs, action_mode=args.action_mode, seed=args.seed,
                       exec_noise=args.exec_noise, record_object=args.record_object and writer is not None)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    report["tasks"] = done["tasks"]
    if writer is not None:
        report["dataset"] = writer.close()
    report["seconds"] = done["seconds"]
    for name, r in report["tasks"].items():
        print(f"{name:28s} {r['success']:4d}/{r['episodes']:<4d} {100 * r['rate']:6.1f}%")
    if args.report:
        tmp = args.report + ".tmp"
        with open(tmp, "w") as f:
            json.dump(report, f, indent=1)
        os.replace(tmp, args.report)
    return report


if __name__ == "__main__":
    cli.run(lambda: 0 if main() else 1, "evla_jax.sim.collect")
