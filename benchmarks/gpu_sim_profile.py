"""The MJX control step profiled by stage on the GPU (issue 41), each stage under its own budget,
the record rewritten after every row:

  render   the batched renderer alone (geom poses given), N x image size
  ik       the action -> joint-target controller (damped least squares IK), N
  success  the success predicate (every kind evaluated, the task's selected), N
  control  the evaluator's control step (queue, mask, ensembler) around a zero policy, N; the
           VLA forward itself is benchmarks/policy_forward.py's
  physics  25 MJX substeps (one control step, no image) for each physics variant (--variants:
           solver iterations, line-search iterations, substeps, contact pairs), each checked
           against the scripted expert's success (a full episode of every task of every suite,
           mixed in one batch) and against MuJoCo C on the same actions (eef drift)
  rollout  (run before physics) the ONE rollout program (evaluation.rollout.rollout_program, ZeroPolicy, rendered):
           env-steps/s, XLA compiles, for every (N, image size); episodes capped at --rollout_steps

  python benchmarks/gpu_sim_profile.py --platform gpu --out $OUT/gpu_sim_profile.json   # the GPU run
  python benchmarks/gpu_sim_profile.py --quick --out /tmp/p.json   # CPU rehearsal (< 3 min): tiny N, and
      the physics / rollout stages on tests/evaluation/fake_env.py (MJX compiles for minutes on XLA CPU)

Variants are "name:key=value,key=value" (keys of sim.env.EnvConfig.physics), e.g.
"it4:iterations=4,ls_iterations=4". Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

BUDGET = {"render": 30, "ik": 10, "success": 10, "control": 10, "rollout": 160, "physics": 100}
# ordered by what is left to learn: the cut (12 substeps, distractor contacts off) ran at 16.7k
# env-steps/s on an H200 but is not faithful on MuJoCo C (benchmarks/results/physics_fidelity_cpu.md:
# 12 substeps soften the grasp below the contacts' 10 ms time constant, distractors without contacts
# fall through the board); 4 solver iterations and 20 substeps keep the expert at 100% there
VARIANTS = ("base:", "it4:iterations=4,ls_iterations=4", "cut20:iterations=4,ls_iterations=4,substeps=20",
            "sub20:substeps=20", "cut:iterations=4,ls_iterations=4,substeps=12,contact=no_distractors")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--stages", nargs="+", default=list(BUDGET), choices=list(BUDGET))
    p.add_argument("--n", type=int, nargs="+", default=None, help="env counts (gpu: 4096 1024)")
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="image sizes (64 128)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--check", nargs="+", default=["cut20"],
                   help="variants also checked by expert success and MJX vs MuJoCo C (base: 100%%, 0.38 mm)")
    p.add_argument("--rollout_steps", type=int, default=None, help="episode cap in the rollout stage (gpu 20)")
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--budget_scale", type=float, default=1.0)
    p.add_argument("--fake_env", action="store_true", help="physics / rollout on the point-mass test env")
    p.add_argument("--mjx", action="store_true", help="real MJX even in a CPU --quick run (compiles for minutes)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    a.n = a.n or ([2] if a.quick else [4096, 1024])
    a.sizes = a.sizes or ([16] if a.quick else [64, 128])
    a.reps = a.reps or (2 if a.quick else 5)
    a.rollout_steps = a.rollout_steps or (6 if a.quick else 20)
    return a


def _variant(text):
    name, _, kv = text.partition(":")
    opts = []
    for item in filter(None, kv.split(",")):
        k, _, v = item.partition("=")
        opts.append((k, v if k == "contact" else int(v)))
    return name, tuple(sorted(opts))


def _time(f, reps):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(f())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return first, ts[len(ts) // 2]


def _poses(n):
    """Geom poses, looks, arm qpos and TaskSpecs of n envs (MuJoCo C kinematics of layouts cycled over
    every task of every suite)."""
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from evla_jax.sim import layout, model as sim_model, tasks

    m, info = sim_model.load_model(), sim_model.scene_info()
    every = [t for s in tasks.SUITES for t in tasks.suite(s)]
    d = mujoco.MjData(m)
    rows = []
    for i in range(min(n, 8)):
        lay = layout.sample_layout(jax.random.key(i), every[i % len(every)])
        d.qpos[:] = np.asarray(lay.qpos0)
        mujoco.mj_kinematics(m, d)
        rows.append((np.array(d.geom_xpos, np.float32), np.array(d.geom_xmat, np.float32).reshape(-1, 3, 3),
                     lay.appearance, np.array(d.qpos, np.float32), np.asarray(lay.start_xy)))
    pick = [rows[i % len(rows)] for i in range(n)]
    stack = lambda k: jnp.asarray(np.stack([r[k] for r in pick]))  # noqa: E731
    looks = jax.tree.map(lambda *x: jnp.stack(x), *[r[2] for r in pick])
    spec = tasks.stack_specs([every[i % len(every)] for i in range(n)])
    return stack(0), stack(1), looks, stack(3), stack(4), spec, info


def stage_render(a, rec, budget):
    import jax

    from evla_jax.sim import render

    deadline = time.monotonic() + budget
    for size in a.sizes:
        for n in a.n:
            if time.monotonic() > deadline:
                rec.add(dict(stage="render", n=n, image_size=size, skipped="budget"))
                continue
            gx, gm, looks, _, _, _, _ = _poses(n)
            chunk = min(n, 256)
            f = jax.jit(lambda gx, gm, lk, s=size: jax.lax.map(
                lambda x: render.render(None, x[0], x[1], x[2], s, s), (gx, gm, lk), batch_size=chunk))
            first, dt = _time(lambda: f(gx, gm, looks), a.reps)
            rec.add(dict(stage="render", n=n, image_size=size, first_s=first, ms=dt * 1e3, images_per_s=n / dt))


def stage_small(a, rec, budget, what):
    import jax
    import jax.numpy as jnp

    from evla_jax.actions.registry import get_ensembler
    from evla_jax.evaluation import control, policy as P
    from evla_jax.sim import kinematics, tasks

    deadline = time.monotonic() + budget
    for n in a.n:
        if time.monotonic() > deadline:
            rec.add(dict(stage=what, n=n, skipped="budget"))
            continue
        _, _, _, qpos, start_xy, spec, info = _poses(n)
        act = jnp.zeros((n, 7)).at[:, 0].set(0.01)
        q_cmd = qpos[:, jnp.asarray(info.arm_qadr)]
        if what == "ik":
            f = jax.jit(jax.vmap(kinematics.controller))
            args = (q_cmd, act)
        elif what == "success":
            f = jax.jit(jax.vmap(tasks.success))
            args = (spec, start_xy, qpos)
        else:
            pol = P.ZeroPolicy()
            groups = [control.Group(get_ensembler("adahorizon"), n)]
            cs = control.init_control(groups, pol.chunk_len, pol.action_dim)
            obs = {"proprio": jnp.zeros((n, 8)), "image": None, "wrist_image": None}
            ctx = {"task_id": jnp.zeros(n, jnp.int32), "t": jnp.int32(0), "env": jnp.arange(n)}
            f = jax.jit(lambda cs, obs, ctx: control.control_step(groups, pol.apply, (), cs, obs, ctx))
            args = (cs, obs, ctx)
        first, dt = _time(lambda: f(*args), a.reps)
        rec.add(dict(stage=what, n=n, first_s=first, ms=dt * 1e3, per_env_us=dt / n * 1e6))


def _agree(a, cfg, steps=20, same_physics=False):
    """MJX (variant cfg) vs MuJoCo C on the MJX expert's actions: max eef drift (m). MuJoCo C runs the
    scene as built (the variant's distance from the twin), or with the variant's own options
    (same_physics: MJX's agreement with MuJoCo C on the same physics)."""
    import jax
    import numpy as np

    from evla_jax.sim import collect, cpu_env, tasks

    task = tasks.get_task("pick_block_left")
    keys = jax.random.split(jax.random.key(11), 1)
    prog = collect._mjx_collector(cfg, steps)
    rec, _ = jax.device_get(prog(keys, jax.random.split(jax.random.key(12), 1), tasks.batch_spec(task, 1)))
    acts = np.array(rec["action"][:, 0])
    acts[:, 6] = (1.0 - acts[:, 6]) / 2.0  # back from LIBERO's gripper
    c = cpu_env.CpuEnv(task, 1, render=False, nthread=1, physics=tuple(cfg.physics) if same_physics else ())
    obs = c.reset(keys)
    drift = []
    for t in range(steps):
        drift.append(float(np.abs(rec["state"][t, 0, :3] - obs["proprio"][0, :3]).max()))
        obs, _, _ = c.step(acts[t:t + 1])
    c.close()
    return max(drift)


def stage_physics(a, rec, budget):
    import jax

    from evla_jax.sim import collect, env as sim_env, tasks

    deadline = time.monotonic() + budget
    n = max(a.n)
    est = None
    for text in a.variants:
        name, opts = _variant(text)
        left = deadline - time.monotonic()
        if est is not None and left < est:
            rec.add(dict(stage="physics", variant=name, skipped=f"budget: {left:.0f}s left, a variant ~{est:.0f}s"))
            continue
        t0 = time.perf_counter()
        row = dict(stage="physics", variant=name, physics=dict(opts), n=n)
        if a.fake_env:
            row["note"] = "fake env: MJX not run (CPU rehearsal)"
            rec.add(row)
            continue
        cfg = sim_env.EnvConfig(render=False, physics=opts)
        _, sub = sim_env.physics_model(opts)
        every = [t for s in tasks.SUITES for t in tasks.suite(s)]
        spec = tasks.stack_specs([every[i % len(every)] for i in range(n)])
        keys = jax.random.split(jax.random.key(0), n)
        reset = jax.jit(lambda k, sp: sim_env.reset(k, sp, cfg)[0])
        step = jax.jit(lambda s, act: sim_env.step(s, act, None, cfg)[0])
        s = reset(keys, spec)
        act = jax.numpy.zeros((n, 7)).at[:, 6].set(1.0)
        first, dt = _time(lambda: step(s, act), a.reps)
        row.update(substeps=sub, step_first_s=first, control_step_ms=dt * 1e3, env_steps_per_s=n / dt,
                   substeps_per_s=n * sub / dt)
        rec.add(row)  # the timing first: a check cut by the call's limit keeps it
        row = dict(stage="physics", variant=name, what="checks", physics=dict(opts), n=n)
        if name in a.check and time.monotonic() < deadline:  # the expert's success: every task of every suite in one batch
            t1 = time.perf_counter()
            steps = 8 if a.quick else collect.MJX_STEPS
            prog = collect._mjx_collector(cfg, steps)
            _, succ = prog(keys, jax.random.split(jax.random.key(1), n), spec)
            ok = jax.device_get(succ)
            rates = {f"{t.suite}/{t.name}": float(ok[i::len(every)].mean()) for i, t in enumerate(every)
                     if i < n}
            row.update(expert_s=time.perf_counter() - t1, expert_min_success=min(rates.values()),
                       expert_mean_success=sum(rates.values()) / len(rates),
                       expert_failed_tasks=[k for k, v in rates.items() if v < 1.0][:20])
        if name in a.check and time.monotonic() < deadline:
            row["mjx_vs_c_max_eef_m"] = _agree(a, cfg, 4 if a.quick else 20)
            if opts:
                row["mjx_vs_c_same_physics_max_eef_m"] = _agree(a, cfg, 4 if a.quick else 20, same_physics=True)
        row["seconds"] = time.perf_counter() - t0
        est = max(est or 0.0, row["seconds"])
        if len(row) > 6:
            rec.add(row)


def stage_rollout(a, rec, budget):
    import jax

    from evla_jax import jax_cache
    from evla_jax.actions.registry import get_ensembler
    from evla_jax.evaluation import control, policy as P, rollout
    from evla_jax.sim import tasks

    env = None
    pol = P.ZeroPolicy()
    if a.fake_env:
        from tests.evaluation import fake_env
        env, pol = fake_env.ENV, fake_env.ToGoal()
    deadline = time.monotonic() + budget
    est = None
    every = [t for s in tasks.SUITES for t in tasks.suite(s)]
    for size in a.sizes:
        for n in sorted(a.n, reverse=True):
            left = deadline - time.monotonic()
            if est is not None and left < est:
                rec.add(dict(stage="rollout", n=n, image_size=size, skipped=f"budget: {left:.0f}s left"))
                continue
            groups = [control.Group(get_ensembler("ar"), n)]
            mix = [dataclasses.replace(every[i % len(every)], max_steps=a.rollout_steps) for i in range(n)]
            with jax_cache.CompileCounter() as c:
                t0 = time.perf_counter()
                r = rollout.run_batch_mjx(pol, groups, mix, 0, jax.random.split(jax.random.key(0), n),
                                          render_size=size, render=True, env=env)
                first = time.perf_counter() - t0
            t0 = time.perf_counter()
            r = rollout.run_batch_mjx(pol, groups, mix, 0, jax.random.split(jax.random.key(1), n),
                                      render_size=size, render=True, env=env)
            dt = time.perf_counter() - t0
            steps = int(r.length.max())
            est = max(est or 0.0, first + dt)
            rec.add(dict(stage="rollout", n=n, image_size=size, steps=steps, first_s=first, run_s=dt,
                         env_steps_per_s=n * steps / dt, xla_compiles=c.compiles, cache_hits=c.hits,
                         program_compiles=c.compiles_of("_rollout_program"), fake_env=bool(a.fake_env)))


def main(argv=None):
    a = parse_args(argv)
    import jax

    from sim import Recorder  # benchmarks/sim.py's: the record rewritten atomically after every row
    from evla_jax import jax_cache

    platform = a.platform or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    a.fake_env = a.fake_env or (a.quick and platform == "cpu" and not a.mjx)
    cache = jax_cache.enable()
    import mujoco

    out = a.out or os.path.join(ROOT, "benchmarks", "results", f"gpu_sim_profile_{platform}{'_quick' if a.quick else ''}.json")
    rec = Recorder(a, out)
    dev = jax.devices()[0]
    scale = a.budget_scale
    rec.start(dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                   command=" ".join([os.path.basename(sys.executable)] + sys.argv),
                   device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", cpu_count=os.cpu_count(),
                   jax=jax.__version__, mujoco=mujoco.__version__, quick=a.quick, cache_dir=cache,
                   fake_env=a.fake_env, budgets={k: v * scale for k, v in BUDGET.items()}))
    t_all = time.perf_counter()
    for st in a.stages:
        t0 = time.perf_counter()
        b = BUDGET[st] * scale
        try:
            if st == "render":
                stage_render(a, rec, b)
            elif st in ("ik", "success", "control"):
                stage_small(a, rec, b, st)
            elif st == "physics":
                stage_physics(a, rec, b)
            elif st == "rollout":
                stage_rollout(a, rec, b)
        except Exception as e:  # recorded; the other stages still run
            rec.add(dict(stage=st, error=f"{type(e).__name__}: {e}"[:500]))
        rec.add(dict(stage=st, what="stage_seconds", seconds=time.perf_counter() - t0, budget_s=b))
    rec.record["total_s"] = time.perf_counter() - t_all
    rec.flush()
    print(f"\n{'stage':8s} {'variant':8s} {'N':>6s} {'img':>4s} {'ms':>9s} {'env-steps/s':>12s}  note")
    for r in rec.rows:
        if r.get("what") == "stage_seconds":
            continue
        ms = r.get("ms", r.get("control_step_ms"))
        eps = r.get("env_steps_per_s", r.get("images_per_s"))
        note = {k: r[k] for k in ("skipped", "error", "expert_min_success", "mjx_vs_c_max_eef_m", "program_compiles",
                                  "note") if k in r}
        print(f"{r['stage']:8s} {str(r.get('variant', '')):8s} {str(r.get('n', '')):>6s} {str(r.get('image_size', '')):>4s} "
              f"{'' if ms is None else f'{ms:9.2f}':>9s} {'' if eps is None else f'{eps:12.0f}':>12s}  {note or ''}")
    print(f"written: {out}")


if __name__ == "__main__":
    main()
