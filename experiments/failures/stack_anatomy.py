"""Where does a trained policy fail to stack? Per episode of stack_block_on_block2: when the gripper
first closed, when the red block rose, how high it went, how close above the blue block (block2)
it came while lifted, where it was let go, the end-state terms of the success condition
(sim/tasks.py success: xy < 25 mm, resting on block2's top within 12 mm, block2 on the board,
not held), how far block2 was pushed; beside the scripted expert on the same layouts.

  python experiments/failures/stack_anatomy.py --checkpoint runs/wpn_h8_5k
  python experiments/failures/stack_anatomy.py --checkpoint runs/wpn_h8_5k --no_expert --assist_lift 0.08 \\
      --out experiments/failures/results/stack_anatomy_assist.json

Runs the policy (load_policy, the evaluator's jitted control step, --ensembler) and the expert on
MuJoCo C with the episode keys eval.py's sweep gives (seed, suite "real", task, episode 0..N-1),
on VALIDATION seeds only (config.seed + 100000): seeds of the evaluation stream (200000..299999)
are refused. The counterfactuals --binarize_grip and --assist_lift change the policy's executed
actions, so their numbers describe a modified policy, not the trained one. Prints one line per
episode and a min-max summary per kind, writes experiments/failures/results/stack_anatomy_cpu.json (and,
with --traces, every step). Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository

TASK = "stack_block_on_block2"
SUITE = "real"
COLUMNS = ("t_close", "t_lift", "max_lift_cm", "min_xy_lifted_mm", "t_release", "rel_xy_mm", "rel_above_b2top_mm",
           "end_xy_mm", "end_rest_err_mm", "end_b2_dz_mm", "b2_pushed_mm", "end_held", "end_grip")


def validation_seeds(text: str) -> list[int]:
    """The comma-separated seeds, refusing any of the evaluation stream (recipes/pipeline.py)."""
    from evla_jax.recipes.pipeline import EVAL_SEED_OFFSET, VAL_SEED_OFFSET

    seeds = [int(s) for s in text.split(",") if s]
    bad = [s for s in seeds if EVAL_SEED_OFFSET <= s < EVAL_SEED_OFFSET + VAL_SEED_OFFSET]
    if bad:
        raise SystemExit(f"--seeds {bad}: evaluation-stream seeds (config.seed + {EVAL_SEED_OFFSET}) are kept for "
                         f"the final evaluation and never diagnosed on; use validation seeds (config.seed + "
                         f"{VAL_SEED_OFFSET}, e.g. 100007)")
    return seeds


def episode_row(block, block2, grip, held, block_start, block2_start) -> dict:
    """One episode's numbers. block, block2: [L, 3] positions (m) after each of its L actions;
    grip: [L] gripper commands (1 open .. 0 closed); held: [L]; *_start: [3] at reset.
    Steps are 1-based (step t: the t-th action and the state after it); None where it never happened."""
    from evla_jax.sim import model as sim_model

    rest = sim_model.scene_info().rest_z
    z_b, z_b2 = rest["block"], rest["block2"]
    xy = np.linalg.norm(block[:, :2] - block2[:, :2], axis=1)
    lifted = block[:, 2] > block_start[2] + 0.01
    closed = np.flatnonzero(grip < 0.5)
    close = int(closed[0]) if len(closed) else None
    opened = np.flatnonzero((np.arange(len(grip)) > close) & (grip >= 0.5)) if close is not None else []
    rel = int(opened[0]) if len(opened) else None
    step = lambda i: None if i is None else i + 1
    return {"t_close": step(close), "t_lift": step(int(np.argmax(lifted)) if lifted.any() else None),
            "max_lift_cm": float((block[:, 2].max() - block_start[2]) * 100),
            "min_xy_lifted_mm": float(xy[lifted].min() * 1e3) if lifted.any() else None,
            "t_release": step(rel),
            "rel_xy_mm": None if rel is None else float(xy[rel] * 1e3),
            "rel_above_b2top_mm": None if rel is None else float((block[rel, 2] - z_b - block2[rel, 2] - z_b2) * 1e3),
            "end_xy_mm": float(xy[-1] * 1e3),  # success needs < 25
            "end_rest_err_mm": float((block[-1, 2] - block2[-1, 2] - z_b2 - z_b) * 1e3),  # |.| < 12
            "end_b2_dz_mm": float((block2[-1, 2] - z_b2) * 1e3),  # < 12
            "b2_pushed_mm": float(np.linalg.norm(block2[-1, :2] - block2_start[:2]) * 1e3),
            "end_held": bool(held[-1]),  # must be False
            "end_grip": float(grip[-1])}


def run_episodes(kind: str, task, keys, policy=None, ensembler="act_temporal", binarize_grip=False,
                 assist_lift=0.0) -> dict:
    """Episodes of the expert or the policy, one env each. Returns per state ("T+1 N ..." from the
    reset on) block, block2, held, eef_z; per action "T N 7" action; per env success, length."""
    import jax

    from evla_jax.actions.registry import ensembler_from_config
    from evla_jax.evaluation import control, policy as P, rollout
    from evla_jax.sim import cpu_env, tasks as sim_tasks

    probe = jax.jit(jax.vmap(lambda q: {"block": sim_tasks.body_pos(q, "block"), "held": sim_tasks.held(q, "block"),
                                        "block2": sim_tasks.body_pos(q, "block2"), "eef_z": sim_tasks.eef_pos(q)[2]}))
    n = keys.shape[0]
    if kind == "policy":
        absolute = policy.action_mode == "absolute"
        env = cpu_env.CpuEnv(task, n, image_size=policy.image_size or 64, wrist=policy.needs_wrist,
                             render=policy.needs_images, absolute=absolute, nthread=max(1, min(os.cpu_count() or 1, n)))
        params = policy.batch_params(task, keys, "cpu")
        groups = [control.Group(ensembler_from_config({"name": ensembler}), n)]
        step = rollout._cpu_step(policy, groups, absolute)  # the evaluator's own compiled step (run_batch_cpu)
        cs = jax.device_put(control.init_control(groups, policy.chunk_len, policy.action_dim), jax.devices()[0])
    else:
        env = cpu_env.CpuEnv(task, n, render=False)
    try:
        obs = env.reset(keys)
        if kind == "expert":
            env.expert_init(P.expert_keys(keys))
        done, held_for, assisted = np.zeros(n, bool), np.zeros(n, int), np.zeros(n, bool)
        states, actions, alive = [jax.device_get(probe(env.qpos.astype(np.float32)))], [], []
        for t in range(task.max_steps):
            alive.append(~done)
            s = states[-1]
            if kind == "expert":
                action = env.expert_action()
            else:
                cs, action, _ = step(params, cs, rollout._obs(obs), 0, t, done)
                action = np.array(action)
                if binarize_grip:  # counterfactual: the gripper command thresholded at half open
                    action[:, 6] = (action[:, 6] > 0.5).astype(np.float32)
                if assist_lift > 0:  # counterfactual: once the block is held 3 steps (the fingers have
                    # closed), dz raises the gripper to assist_lift m at <= 27 mm a step, once an episode
                    held_for = np.where(s["held"], held_for + 1, 0)
                    holding = held_for >= 3
                    assisted |= holding & (s["eef_z"] >= assist_lift - 0.003)
                    on = holding & ~assisted
                    action[on, 2] = np.clip(assist_lift - s["eef_z"][on], 0.0, 0.027)
            obs, done, _ = env.step(action)
            actions.append(np.asarray(action, np.float32))
            states.append(jax.device_get(probe(env.qpos.astype(np.float32))))
            if done.all():
                break
        success = env.success.copy()
    finally:
        env.close()
    return {**{k: np.stack([s[k] for s in states]) for k in states[0]}, "action": np.stack(actions),
            "success": success, "length": np.stack(alive).sum(0)}


def rows_of(kind, r, labels) -> list[dict]:
    rows = []
    for i, (seed, ep) in enumerate(labels):
        L = int(r["length"][i])
        after = lambda k: r[k][1:L + 1, i]
        rows.append({"kind": kind, "seed": seed, "episode": ep, "success": bool(r["success"][i]), "length": L,
                     **episode_row(after("block"), after("block2"), r["action"][:L, i, 6], after("held"),
                                   r["block"][0, i], r["block2"][0, i])})
    return rows


def summarize(rows) -> dict:
    """Per kind: successes, episodes held at the end, and [min, max] of every other column over the
    episodes where it is defined (None where it never is)."""
    out = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        mine = [r for r in rows if r["kind"] == kind]
        cols = {c: [r[c] for r in mine if r[c] is not None] for c in COLUMNS}
        out[kind] = {"episodes": len(mine), "successes": sum(r["success"] for r in mine),
                     "end_held": sum(cols.pop("end_held")),  # a count, not a range
                     **{c: [min(v), max(v)] if v else None for c, v in cols.items()}}
    return out


def print_tables(rows, summary) -> None:
    fmt = lambda v: "-" if v is None else f"{v:.1f}" if isinstance(v, float) else str(v)
    head = ("kind", "seed", "episode", "success", "length") + COLUMNS
    print("  ".join(head), *("  ".join(fmt(r[c]).rjust(len(c)) for c in head) for r in rows), sep="\n")
    print(f"\n{'':>20}" + "".join(f"{k:>16}" for k in summary))
    for c in ("successes",) + COLUMNS:
        cell = lambda s: (f"{s[c]}/{s['episodes']}" if c in ("successes", "end_held") else
                          "-" if s[c] is None else f"{fmt(s[c][0])}..{fmt(s[c][1])}")
        print(f"{c:>20}" + "".join(cell(s).rjust(16) for s in summary.values()))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a run's workdir (train.py's), restored with load_policy")
    ap.add_argument("--ensembler", default="act_temporal")
    ap.add_argument("--seeds", default="100007,100008", help="validation seeds, comma-separated")
    ap.add_argument("--episodes", type=int, default=8, help="episodes 0..N-1 of each seed")
    ap.add_argument("--binarize_grip", action="store_true",
                    help="COUNTERFACTUAL: execute the policy's gripper command thresholded at 0.5 (0 or 1)")
    ap.add_argument("--assist_lift", type=float, default=0.0,
                    help="COUNTERFACTUAL (m, 0 off): once the block has been held 3 steps, replace the policy's dz "
                         "(x, y, rotation, gripper stay its own) to raise the gripper to this height, at most "
                         "27 mm a step, once per episode")
    ap.add_argument("--no_expert", action="store_true", help="skip the scripted expert's episodes")
    ap.add_argument("--traces", help="also write every step (block, block2, held, action) of every episode here")
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "failures", "results", "stack_anatomy_cpu.json"))
    a = ap.parse_args(argv)
    seeds = validation_seeds(a.seeds)

    import jax
    import jax.numpy as jnp

    from benchmarks import common
    from evla_jax.evaluation import policy as P, rollout
    from evla_jax.sim import tasks as sim_tasks

    task = sim_tasks.get_task(TASK)
    index = [t.name for t in sim_tasks.suite(SUITE)].index(TASK)
    episodes = np.arange(a.episodes)
    keys = jnp.concatenate([rollout.episode_keys(s, SUITE, index, episodes) for s in seeds])
    labels = [(s, int(e)) for s in seeds for e in episodes]
    policy = P.load_policy(a.checkpoint)
    if a.assist_lift > 0 and policy.action_mode == "absolute":
        raise SystemExit("--assist_lift writes a delta dz: the policy acts in absolute mode")
    policy.bind([task.instruction])
    runs = {} if a.no_expert else {"expert": run_episodes("expert", task, keys)}
    runs["policy"] = run_episodes("policy", task, keys, policy, a.ensembler, a.binarize_grip, a.assist_lift)
    rows = [row for kind, r in runs.items() for row in rows_of(kind, r, labels)]
    summary = summarize(rows)
    print_tables(rows, summary)
    rec = {**common.record_header("experiments/failures/stack_anatomy.py", argv, "CPU only, MuJoCo C"),
           "backend": {"sim": "MuJoCo C", "jax": jax.default_backend()},
           "checkpoint": os.path.abspath(a.checkpoint), "task": TASK, "seeds": seeds, "episodes": a.episodes,
           "ensembler": a.ensembler, "counterfactual": {"binarize_grip": a.binarize_grip, "assist_lift": a.assist_lift},
           "summary": summary, "rows": rows}
    common.write_record(a.out, rec)
    if a.traces:
        def steps(r, i, k):  # states from the reset on (one more than the actions)
            x = r[k][:int(r["length"][i]) + (k != "action"), i]
            return (np.round(x, 5) if x.dtype.kind == "f" else x).tolist()

        common.write_record(a.traces, {"labels": labels, "traces": {
            kind: [{k: steps(r, i, k) for k in ("block", "block2", "held", "action")} for i in range(len(labels))]
            for kind, r in runs.items()}})
    return rec


if __name__ == "__main__":
    main()
