"""The deploy control loop's rate with an exported policy of a given size (random weights).

    python benchmarks/deploy_loop.py --size=small                 # this CPU: export, then both loops
    python benchmarks/deploy_loop.py --size=7b --arms=dry         # on the GPU machine
    python benchmarks/deploy_loop.py --size=7b --serving-layout=int8   # the 24 GB card's layout

It exports a model of `--size` with random weights (the same artifact a checkpoint gives: cpu and
cuda, symbolic batch, AdaHorizon inside), loads it as run_arm.py does, and runs the loop
(frame -> policy -> AdaHorizon -> IK -> safety -> arm) as fast as it goes for --steps steps:
  sim  the simulated arm with its rendered camera (adds MuJoCo physics and the ray-cast render)
  dry  the serial arm's path without a port (--dry-run): calibration and pulses, a fixed frame
Prints a table of per-stage times and the achieved rate; appends the rows with card, command and
date to benchmarks/results/deploy_loop_<platform>.json. (A benchmark of deploy/, kept here with
the others; it imports deploy/ and evla_jax, with the repository root importable: `pip install -e .`
or PYTHONPATH=. as every benchmark.) Random weights make the actions
meaningless (the arm wanders, IK rejects some targets): only the timing is the point.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def random_export(size: str, out: str, seed: int = 0, serving_layout: str = "auto") -> float:
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from evla_jax.export import export_policy
    from evla_jax.models.config import get_model_config

    cfg = get_model_config(size)
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(seed))))
    leaves, treedef = jax.tree_util.tree_flatten(abstract)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    fill = jax.jit(lambda k, s: 0.02 * jax.random.normal(k, s.shape, s.dtype), static_argnums=1)
    state = jax.tree_util.tree_unflatten(treedef, [
        fill(k, jax.ShapeDtypeStruct(s.shape, s.dtype)) if jnp.issubdtype(s.dtype, jnp.floating)
        else jnp.zeros(s.shape, s.dtype) for k, s in zip(keys, leaves)])
    lim = [0.001] * 3 + [0.005] * 3  # 1 mm, 0.3 deg a step: the arm drifts slowly, IK stays valid
    stats = {"evla_sim_bench": {"action": {"q01": [-v for v in lim] + [0.0], "q99": lim + [1.0],
                                           "mask": [True] * 6 + [False]},
                                "proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}}
    t0 = time.perf_counter()
    export_policy(graphdef, state, cfg, stats, None, out, overwrite=True, serving_layout=serving_layout)
    return time.perf_counter() - t0


def run(arm_kind: str, policy, steps: int, ik_backend: str) -> dict:
    from deploy.arm import DryRunArm, SimArm
    from deploy.camera import SimCamera
    from deploy.controller import ControlLoop, LoopConfig
    from deploy.ik import IKSolver

    if arm_kind == "sim":
        robot = SimArm(image_size=policy.input_size)
        robot.connect()
        camera = SimCamera(robot.render)
    else:
        robot = DryRunArm()
        robot.connect()
        frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
        camera = SimCamera(lambda: frame)
    ik = IKSolver(backend=ik_backend)
    policy.reset(new_task=True)
    policy.infer(np.zeros((policy.input_size,) * 2 + (3,), np.uint8), "warm up", np.zeros(8, np.float32))
    cfg = LoopConfig(realtime=False, max_steps=steps, print_every=0, max_ik_failures=10**9)
    report = ControlLoop(robot, camera, policy, ik, "pick up the ball and place it away from the robot", cfg).run()
    if arm_kind == "sim":  # the episode may end early on success/done: that is fine for timing
        robot.disconnect()
    return {"arm": arm_kind, "ik": ik_backend, "steps": report.steps, "hz": report.hz,
            "policy_calls": report.policy_calls, "ik_rejections": report.ik_rejections,
            **{f"{k}_ms": v["mean"] for k, v in report.timings.items()},
            **{f"{k}_p95_ms": v["p95"] for k, v in report.timings.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="small", choices=("debug", "small", "7b"))
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--arms", default="sim,dry")
    p.add_argument("--ik", default="ikpy,jax")
    p.add_argument("--export", default=None, help="reuse an exported folder instead of exporting")
    p.add_argument("--serving-layout", default="auto",
                   choices=("auto", "fused", "int8", "int4", "fp8", "as_trained"),
                   help="the exported layout (evla_jax/export.py; auto: the measured rule)")
    a = p.parse_args(argv)
    import jax

    from deploy.policy import LocalPolicy

    out = a.export or os.path.join(tempfile.mkdtemp(), f"bench_{a.size}")
    export_s = random_export(a.size, out, serving_layout=a.serving_layout) if a.export is None else 0.0
    t0 = time.perf_counter()
    policy = LocalPolicy(out)
    policy.infer(np.zeros((policy.input_size,) * 2 + (3,), np.uint8), "warm up", None)
    load_s = time.perf_counter() - t0
    rows = [run(arm, policy, a.steps, ik) for arm in a.arms.split(",") for ik in a.ik.split(",")]
    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", dev.platform)
    print(f"\n{a.size} model on {card}: export {export_s:.1f} s, load + first call {load_s:.1f} s")
    cols = ["arm", "ik", "steps", "hz", "loop_ms", "policy_ms", "ik_ms", "send_ms", "camera_ms", "policy_calls",
            "ik_rejections"]
    print(" | ".join(f"{c:>12}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r[c]:>12.1f}" if isinstance(r[c], float) else f"{r[c]:>12}" for c in cols))
    res_dir = os.path.join(REPO, "benchmarks", "results")
    os.makedirs(res_dir, exist_ok=True)
    path = os.path.join(res_dir, f"deploy_loop_{dev.platform}.json")
    entry = {"benchmark": "deploy_loop", "size": a.size, "card": card, "host": platform.node(),
             "cpus": os.cpu_count(), "jax": jax.__version__,
             "date": datetime.datetime.now().isoformat(timespec="seconds"),
             "command": "benchmarks/deploy_loop.py " + " ".join(argv if argv is not None else sys.argv[1:]),
             "serving_layout": policy.exported.manifest["model"].get("serving_layout"),
             "export_s": export_s, "load_first_call_s": load_s, "rows": rows}
    from benchmarks.common import append_record

    append_record(path, entry, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
