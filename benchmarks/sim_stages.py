"""The stages of benchmarks/sim.py (the renderer old vs new, MJX rows, compile, CPU rows, expert
success, MJX vs MuJoCo C, physics cost). Each takes the parsed args, the Recorder and its time
budget, and adds rows; see benchmarks/sim.py for how to run them. Measures only.
"""

from __future__ import annotations

import os
import time

def pin(cores):
    """Pin every thread of this process (XLA's pools too) to `cores` (a set of CPU ids)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:
            pass


def _cpu_times(fn, reps, rounds=5):
    """Best-of-rounds (wall ms, process CPU ms) per call of fn()."""
    best_w, best_c = 1e18, 1e18
    for _ in range(rounds):
        w, c = time.perf_counter(), time.process_time()
        for _ in range(reps):
            fn()
        best_w = min(best_w, (time.perf_counter() - w) / reps * 1e3)
        best_c = min(best_c, (time.process_time() - c) / reps * 1e3)
    return best_w, best_c


# ---------------------------------------------------------------- stage: the renderer on the CPU

def stage_render(a, rec, budget):
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    import render_mjxray
    import render_prev  # the renderer as of cfd5be6, frozen: the side-by-side baseline (issue 41)
    from evla_jax.sim import kinematics, layout, model as sim_model, render, tasks
    from mujoco import mjx

    del budget  # a handful of images: it always runs to the end
    cpu = jax.devices("cpu")[0]
    m = sim_model.load_model()
    info = sim_model.scene_info()
    names = ["real/pick_block_away", "static_distractors/pick_rock_left", "ood_env/open_drawer",
             "dynamic_distractor/stack_block_on_block2"]
    states = []
    d = mujoco.MjData(m)
    for i, n in enumerate(names):
        lay = layout.sample_layout(jax.random.key(100 + i), tasks.get_task(n))
        d.qpos[:] = np.asarray(lay.qpos0)
        d.mocap_pos[0] = np.asarray(layout.mover_pos(lay, 1.0))
        mujoco.mj_forward(m, d)
        states.append(jax.device_put((jnp.asarray(d.geom_xpos, jnp.float32),
                                      jnp.asarray(d.geom_xmat.reshape(-1, 3, 3), jnp.float32), lay.appearance,
                                      jnp.asarray(d.qpos[list(info.arm_qadr)], jnp.float32)), cpu))
    qpos1 = np.array(layout.sample_layout(jax.random.key(101), tasks.get_task(names[1])).qpos0)
    with jax.default_device(cpu):
        mx = mjx.put_model(m)
        pin({sorted(os.sched_getaffinity(0))[0]})
        try:
            dd = mujoco.MjData(m)
            dd.qpos[:] = qpos1

            def physics():
                for _ in range(info.substeps):
                    mujoco.mj_step(m, dd)
            phys_w, phys_c = _cpu_times(physics, 5)
            rec.add(dict(stage="render", what="mujoco_c_control_step", cores=1, ms_wall=phys_w, ms_cpu=phys_c,
                         substeps=info.substeps))
            for size in sorted(set(a.sizes) | ({64} if not a.quick else set())):
                new = jax.jit(lambda gx, gm, look, s=size: render.render(None, gx, gm, look, s, s))
                old = jax.jit(lambda gx, gm, look, s=size: render_mjxray.render(mx, gx, gm, look, s, s))
                wr_new = jax.jit(lambda gx, gm, look, q, s=size: render.render_wrist(None, gx, gm, look,
                                                                                    *kinematics.fk(q), s, s))
                wr_old = jax.jit(lambda gx, gm, look, q, s=size: render_mjxray.render_wrist(mx, gx, gm, look,
                                                                                           *kinematics.fk(q), s, s))
                prev = jax.jit(lambda gx, gm, look, s=size: render_prev.render(None, gx, gm, look, s, s))
                wr_prev = jax.jit(lambda gx, gm, look, q, s=size: render_prev.render_wrist(None, gx, gm, look,
                                                                                         *kinematics.fk(q), s, s))
                diffs = {}
                for gx, gm, look, q in states:
                    for kind, (fn, fo, fp, args) in {"third_person": (new, old, prev, (gx, gm, look)),
                                                     "wrist": (wr_new, wr_old, wr_prev, (gx, gm, look, q))}.items():
                        x = np.asarray(fn(*args)).astype(int)
                        for base, f in (("old", fo), ("prev", fp)):
                            y = np.asarray(f(*args)).astype(int)
                            diffs.setdefault((base, kind), []).append((np.abs(x - y).mean(),
                                                                       (np.abs(x - y).max(-1) > 30).mean()))
                row = dict(stage="render", what="image_ms_side_by_side", image_size=size, cores=1,
                           physics_control_step_ms_cpu=phys_c)
                for i, (gx, gm, look, q) in enumerate(states):  # every state, interleaved: same load for both
                    for name, f, reps, rounds in (("new", new, 5, 5), ("prev", prev, 5, 5), ("old", old, 2, 3)):
                        if name == "old" and i:
                            continue  # the mjx.ray renderer: one state (it is slow)
                        w, c = _cpu_times(lambda: jax.block_until_ready(f(gx, gm, look)), reps, rounds=rounds)
                        row.setdefault(f"{name}_ms_cpu_by_state", []).append(round(c, 4))
                        row.setdefault(f"{name}_ms_wall_by_state", []).append(round(w, 4))
                for name in ("new", "prev", "old"):
                    row[f"{name}_ms_cpu"] = float(np.median(row[f"{name}_ms_cpu_by_state"]))
                    row[f"{name}_ms_wall"] = float(np.median(row[f"{name}_ms_wall_by_state"]))
                row["new_over_physics"] = row["new_ms_cpu"] / phys_c
                row["prev_over_physics"] = row["prev_ms_cpu"] / phys_c
                row["new_over_prev"] = row["new_ms_cpu"] / row["prev_ms_cpu"]
                for (base, kind), v in diffs.items():
                    row[f"{base}_vs_new_{kind}_mean_abs_0_255"] = float(np.mean([x[0] for x in v]))
                    row[f"{base}_vs_new_{kind}_frac_pixels_over_30"] = float(np.mean([x[1] for x in v]))
                rec.add(row)
        finally:
            pin(set(range(os.cpu_count() or 1)))


# ---------------------------------------------------------------- MJX programs

def _mixed_tasks(n, suites=None):
    from evla_jax.sim import tasks

    every = [t for s in (suites or tasks.SUITES) for t in tasks.suite(s)]
    return [every[i % len(every)] for i in range(n)], every


_PROGRAMS = {}


def _mjx_programs(size, render=True):
    """(start(keys, spec) -> (state, es), run(state, es) -> (state, es, checksum)) for a cfg; jitted."""
    import jax
    import jax.numpy as jnp

    from evla_jax.sim import env as sim_env

    key = (size, render)
    if key not in _PROGRAMS:
        cfg = sim_env.EnvConfig(image_size=size, render=render)
        steps = _PROGRAMS.get("steps", 20)

        def start(keys, spec):
            s, _ = sim_env.reset(keys, spec, cfg)
            return s, sim_env.expert_init(keys, s)

        def run(s, es):
            def body(carry, _):
                s, es = carry
                act, es = sim_env.expert_act(es, s)
                s, o, _, _ = sim_env.step(s, act, None, cfg)
                img = o["image"][:, 0, 0, 0].astype(jnp.float32) if render else o["proprio"][:, 0]
                return (s, es), (act[:1], o["proprio"][:1], img.sum())  # env 0's actions: the agree stage
            (s, es), out = jax.lax.scan(body, (s, es), None, length=steps)
            return s, es, out

        _PROGRAMS[key] = (jax.jit(start), jax.jit(run))
    return _PROGRAMS[key]


def _mjx_row(n, size, render=True, tasks_=None):
    """(compile s, run s, env-steps/s) of the rollout program at N = n."""
    import jax

    from evla_jax.sim import tasks

    start, run = _mjx_programs(size, render)
    ts, _ = _mixed_tasks(n) if tasks_ is None else (tasks_, None)
    keys = jax.random.split(jax.random.key(0), n)
    spec = tasks.stack_specs(ts)
    t0 = time.perf_counter()
    s, es = jax.block_until_ready(start(keys, spec))
    t1 = time.perf_counter()
    jax.block_until_ready(run(s, es))
    t2 = time.perf_counter()
    jax.block_until_ready(run(s, es))
    t3 = time.perf_counter()
    steps = _PROGRAMS["steps"]
    return dict(first_start_s=t1 - t0, first_run_s=t2 - t1, compile_s=(t1 - t0) + max(0.0, (t2 - t1) - (t3 - t2)),
                run_s=t3 - t2, env_steps_per_s=n * steps / (t3 - t2), physics_steps_per_s=25 * n * steps / (t3 - t2))


class _Compiles:
    def __init__(self):
        import jax

        self.n, self.s = 0, 0.0
        jax.monitoring.register_event_duration_secs_listener(self._on)

    def _on(self, event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            self.n += 1
            self.s += duration


def stage_compile(a, rec, budget, compiles):
    """The whole suite (every task of every suite, 48) through one program at one N."""
    import jax

    from evla_jax.sim import tasks

    n = 2 if a.quick else 1024
    size = a.sizes[0]
    c0, s0 = compiles.n, compiles.s
    t0 = time.perf_counter()
    first = _mjx_row(n, size)
    after_first = compiles.n
    _, every = _mixed_tasks(1)
    start, run = _mjx_programs(size)
    keys = jax.random.split(jax.random.key(1), n)
    deadline = time.monotonic() + budget
    done = 0
    for t in every:  # each task alone (a batch of one task), same executables
        if time.monotonic() > deadline:
            break
        s, es = start(keys, tasks.batch_spec(t, n))
        jax.block_until_ready(run(s, es))
        done += 1
    rec.add(dict(stage="compile", n=n, image_size=size, tasks=len(every), tasks_run=done,
                 wall_s=time.perf_counter() - t0, compile_s=first["compile_s"], xla_compiles=after_first - c0,
                 xla_compile_s=compiles.s - s0, xla_compiles_for_other_tasks=compiles.n - after_first))


def stage_mjx(a, rec, budget, compiles):
    # the target rows first (largest N, both sizes), then the rest; a row that won't fit is skipped
    ns = sorted(a.n, reverse=True)
    order = [(size, ns[0]) for size in a.sizes] + [(a.sizes[0], n) for n in ns[1:]] + \
        [(size, n) for size in a.sizes[1:] for n in ns[1:]]
    deadline = time.monotonic() + budget
    est = None
    for size, n in order:
        left = deadline - time.monotonic()
        if est is not None and left < est:
            rec.add(dict(stage="mjx", n=n, image_size=size, skipped=f"budget: {left:.0f}s left, a row ~{est:.0f}s"))
            continue
        c0 = compiles.n
        t0 = time.perf_counter()
        r = _mjx_row(n, size)
        took = time.perf_counter() - t0
        est = max(est or 0.0, took)
        rec.add(dict(stage="mjx", n=n, image_size=size, steps=a.steps, xla_compiles=compiles.n - c0, **r))
    # where the time goes at the largest N: physics + expert alone, render alone
    n = max(a.n)
    left = deadline - time.monotonic()
    if est is not None and left > est:
        r = _mjx_row(n, a.sizes[0], render=False)
        rec.add(dict(stage="mjx", what="no_render", n=n, image_size=0, steps=a.steps, **r))
    left = deadline - time.monotonic()
    if est is not None and left > 0.5 * est:
        rec.add(_render_only_row(a, n, a.sizes[0]))


def _render_only_row(a, n, size):
    import jax

    from evla_jax.sim import env as sim_env, tasks

    ts, _ = _mixed_tasks(n)
    cfg = sim_env.EnvConfig(image_size=size)
    start, _ = _mjx_programs(size)
    s, _ = start(jax.random.split(jax.random.key(0), n), tasks.stack_specs(ts))
    f = jax.jit(lambda d, lay: sim_env._observe(d, lay, cfg)["image"].sum())
    t0 = time.perf_counter()
    jax.block_until_ready(f(s.data, s.layout))
    t1 = time.perf_counter()
    reps = 5
    for _ in range(reps):
        jax.block_until_ready(f(s.data, s.layout))
    dt = (time.perf_counter() - t1) / reps
    return dict(stage="mjx", what="render_only", n=n, image_size=size, compile_s=t1 - t0, images_per_s=n / dt,
                ms_per_batch=dt * 1e3)


# ---------------------------------------------------------------- MuJoCo C + the new renderer

def stage_cpu(a, rec, budget):
    import jax

    from evla_jax.sim import cpu_env, tasks

    n = 2 if a.quick else 16
    steps = 2 if a.quick else 10
    size = 64 if not a.quick else a.sizes[0]
    task = tasks.get_task("static_distractors/pick_block_away")
    deadline = time.monotonic() + budget
    all_cores = sorted(os.sched_getaffinity(0))
    with jax.default_device(jax.devices("cpu")[0]):
        for cores in (1, 2):
            for render in (True, False):
                if time.monotonic() > deadline:
                    rec.add(dict(stage="cpu", cores=cores, render=render, skipped="budget"))
                    continue
                pin(set(all_cores[:cores]))
                try:
                    env = cpu_env.CpuEnv(task, n, image_size=size, render=render, nthread=cores)
                    env.reset(jax.random.split(jax.random.key(0), n))
                    env.expert_init(jax.random.split(jax.random.key(1), n))
                    env.step(env.expert_action())  # warm-up: compiles the jnp parts
                    t0, c0 = time.perf_counter(), time.process_time()
                    for _ in range(steps):
                        env.step(env.expert_action())
                    dt, dc = time.perf_counter() - t0, time.process_time() - c0
                    env.close()
                finally:
                    pin(set(all_cores))
                rec.add(dict(stage="cpu", backend="mujoco_c+new_renderer", cores=cores, n=n, render=render,
                             image_size=size if render else 0, steps=steps, env_steps_per_s=n * steps / dt,
                             cpu_ms_per_env_step=dc / (n * steps) * 1e3))


# ---------------------------------------------------------------- expert success, MJX vs C

def stage_expert(a, rec, budget, mjx_ok):
    import jax
    import numpy as np

    from evla_jax.sim import collect, tasks

    deadline = time.monotonic() + budget
    E = a.expert_episodes
    suites = ["real"] if a.quick else list(tasks.SUITES)
    every = [t for s in suites for t in tasks.suite(s)]
    if a.quick:
        every = [tasks.get_task(n) for n in ("pick_ball_right", "open_drawer")]
    if mjx_ok:  # every task of every suite cycled over one batch: the compile stage's program, no new compile
        n = 2 if a.quick else 1024  # the compile stage's N
        ts = [every[i % len(every)] for i in range(n)]
        start, run = _mjx_programs(a.sizes[0])
        t0 = time.perf_counter()
        s, es = start(jax.random.split(jax.random.key(5), n), tasks.stack_specs(ts))
        for _ in range(-(-max(t.max_steps for t in every) // _PROGRAMS["steps"])):
            s, es, _ = run(s, es)  # done / success latch: steps past an episode's end change nothing
        ok = np.asarray(s.success)
        rates = {f"{t.suite}/{t.name}": float(ok[i::len(every)].mean()) for i, t in enumerate(every)}
        rec.add(dict(stage="expert", backend="mjx", n=n, episodes_per_task=n // len(every),
                     seconds=time.perf_counter() - t0, success=rates, min_success=min(rates.values())))
    left = deadline - time.monotonic()
    if left <= 0:
        rec.add(dict(stage="expert", backend="mujoco_c", skipped="budget"))
        return
    nthread = os.cpu_count() or 1
    with jax.default_device(jax.devices("cpu")[0]):
        r = collect.collect(every, E, None, num_envs=E, nthread=min(nthread, E), order="round", budget_s=left,
                            progress=False)
    rates = {k: v["rate"] for k, v in r["tasks"].items()}
    rec.add(dict(stage="expert", backend="mujoco_c", episodes_per_task=E, rounds=r["rounds"], seconds=r["seconds"],
                 success=rates, min_success=min(rates.values()) if rates else None,
                 note="names are per suite in order: " + ",".join(sorted({t.suite for t in every}))))


def stage_agree(a, rec, budget):
    """MJX and MuJoCo C on the same key and the same (MJX expert's) actions: eef and block drift over
    the first 8 control steps and at the end of the program's steps (N = 1: the mjx stage's program)."""
    import jax
    import numpy as np

    from evla_jax.sim import cpu_env, tasks

    task = tasks.get_task("pick_block_left")
    start, run = _mjx_programs(a.sizes[0])
    keys = jax.random.split(jax.random.key(11), 1)
    s, es = start(keys, tasks.batch_spec(task, 1))
    _, _, (acts, props, _) = run(s, es)
    acts, props = np.asarray(acts)[:, 0], np.asarray(props)[:, 0]
    c = cpu_env.CpuEnv(task, 1, render=False, nthread=1)
    c.reset(keys)
    eef = []
    for t in range(len(acts)):
        o, _, _ = c.step(acts[t:t + 1])
        eef.append(float(np.abs(props[t, :3] - o["proprio"][0, :3]).max()))
    c.close()
    rec.add(dict(stage="agree", task=task.name, steps=len(acts), max_eef_diff_m_first8=max(eef[:8]),
                 max_eef_diff_m=max(eef)))


def stage_physics(a, rec, budget):
    """Contact pairs MJX must test (contype/conaffinity filter), and MuJoCo C's control-step cost
    for solver settings (the scene's are timestep 4 ms x 25, iterations 10, ls_iterations 10)."""
    import mujoco
    import numpy as np

    from evla_jax.sim import layout, model as sim_model, tasks
    import jax

    m = sim_model.load_model()
    names = {int(v): k.replace("mjGEOM_", "").lower() for k, v in mujoco.mjtGeom.__members__.items()}
    kinds = {}
    for i in range(m.ngeom):  # MuJoCo's broad-phase filter: other weld body, not parent/child, masks match
        for j in range(i + 1, m.ngeom):
            bi, bj = m.geom_bodyid[i], m.geom_bodyid[j]
            if m.body_weldid[bi] == m.body_weldid[bj] or m.body_parentid[bi] == bj or m.body_parentid[bj] == bi:
                continue
            if (m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i]):
                k = "-".join(sorted((names[int(m.geom_type[i])], names[int(m.geom_type[j])])))
                kinds[k] = kinds.get(k, 0) + 1
    rec.add(dict(stage="physics", what="contact_candidate_pairs", ngeom=m.ngeom, pairs=sum(kinds.values()),
                 all_pairs=m.ngeom * (m.ngeom - 1) // 2, by_type=kinds))
    lay = layout.sample_layout(jax.random.key(3), tasks.get_task("static_distractors/pick_block_away"))
    deadline = time.monotonic() + budget
    for ts, it, ls in ((0.004, 10, 10), (0.004, 4, 4), (0.008, 10, 10), (0.002, 10, 10)):
        if time.monotonic() > deadline:
            break
        mm = mujoco.MjModel.from_xml_path(sim_model.SCENE_XML)
        mm.opt.timestep, mm.opt.iterations, mm.opt.ls_iterations = ts, it, ls
        d = mujoco.MjData(mm)
        d.qpos[:] = np.asarray(lay.qpos0)
        sub = int(round(0.1 / ts))

        def control_step():
            for _ in range(sub):
                mujoco.mj_step(mm, d)
        w, c = _cpu_times(control_step, 5)
        rec.add(dict(stage="physics", what="mujoco_c_control_step", timestep=ts, substeps=sub, iterations=it,
                     ls_iterations=ls, ms_wall=w, ms_cpu=c))
