"""The policies the deploy loop can drive, behind one small interface.

    policy = make_policy("exports/sim")            # an exported policy folder, run in this process
    policy = make_policy("ws://gpu-box:8765")      # the same, served by deploy/serve_policy.py
    policy = make_policy("expert", robot=sim_arm)  # the simulator's scripted expert (no model)
    policy.reset(); step = policy.infer(frame, instruction, proprio)   # -> PolicyStep

Every policy takes square uint8 frames of `policy.input_size` (deploy.camera.to_square) and
returns a PolicyStep (evla_jax/export_runtime.py) in the dataset's action units: execute
`step.actions[:step.horizon]`, then infer again. `action_mode` says whether those actions are
end-effector deltas or absolute poses. This file knows nothing of IK, servos or cameras.
"""

from __future__ import annotations

import os
import time

import numpy as np

from evla_jax.export_runtime import ExportedPolicy, PolicyStep


class LocalPolicy:
    """An exported policy folder, run in this process (CPU or GPU, whatever jax has)."""

    def __init__(self, directory: str, verify: bool = True):
        self.exported = ExportedPolicy.load(directory, verify=verify)
        self.session = self.exported.session()
        self.input_size = self.exported.input_size
        self.action_mode = self.exported.action_mode
        self.chunk_len = self.exported.chunk_len
        m = self.exported.manifest["model"]
        layout = m.get("serving_layout", "fused")  # what the export serves (evla_jax/export.py)
        self.name = f"export {directory} ({m['name']}, {layout}, {self.exported.ensembler})"

    def reset(self, new_task: bool = False):
        self.session.reset(new_task)

    def infer(self, image, instruction, proprio=None) -> PolicyStep:
        return self.session.infer(image, instruction, proprio if self.exported.use_proprio else None)

    def close(self):
        pass


class ExpertPolicy:
    """The simulator's scripted expert (evla_jax.sim.expert) as a policy: one delta action per
    call, horizon 1. It reads the simulator's state, so it only drives a SimArm; it lets the
    whole loop (camera, IK, safety, arm) run before any model is trained."""

    action_mode = "delta"
    chunk_len = 1

    def __init__(self, robot, seed: int = 0):
        if getattr(robot, "env", None) is None or not hasattr(robot.env, "expert_action"):
            raise ValueError("--policy=expert needs --robot=sim (the expert reads the simulator's state)")
        self.robot, self.seed = robot, seed
        self.input_size = robot.image_size
        self.name = "scripted expert (evla_jax.sim.expert)"

    def reset(self, new_task: bool = False):
        import jax

        self.robot.env.expert_init(jax.random.split(jax.random.PRNGKey(self.seed + 1), 1))

    def infer(self, image, instruction, proprio=None) -> PolicyStep:
        t0 = time.perf_counter()
        a = np.asarray(self.robot.env.expert_action()[0], dtype=np.float32)
        ms = (time.perf_counter() - t0) * 1e3
        z = np.zeros((1, a.size), np.float32)
        return PolicyStep(actions=a[None], horizon=1, mad=np.zeros(1, np.float32), cont=a[None], disc=a[None],
                          confidence=z + 1.0, timing={"device_ms": ms, "total_ms": ms})

    def close(self):
        pass


def default_policy_dir() -> str | None:
    """$EVLA_POLICY, or exports/default under the repository, if it holds an exported policy."""
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for d in (os.environ.get("EVLA_POLICY"), os.path.join(repo, "exports", "default")):
        if d and os.path.isfile(os.path.join(d, "manifest.json")):
            return d
    return None


def make_policy(spec: str, robot=None, token: str | None = None):
    """'auto' | 'expert' | an exported folder | ws://HOST:PORT."""
    if spec == "auto":
        d = default_policy_dir()
        if d is not None:
            return LocalPolicy(d)
        if robot is not None and getattr(robot, "env", None) is not None:
            return ExpertPolicy(robot)
        raise ValueError("no policy: pass --policy=DIR (python -m evla_jax.export --checkpoint=... "
                         "--out=DIR) or --policy=ws://HOST:PORT (python deploy/serve_policy.py)")
    if spec == "expert":
        return ExpertPolicy(robot)
    if spec.startswith(("ws://", "wss://")):
        from deploy.serve_policy import RemotePolicy

        return RemotePolicy(spec, token=token)
    if os.path.isdir(spec):
        return LocalPolicy(spec)
    raise ValueError(f"--policy={spec!r} is neither an exported policy folder, ws://HOST:PORT, "
                     f"'expert' nor 'auto'")
