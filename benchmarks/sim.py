"""The arm's twin at speed, every row in one run: the renderer (old vs new, CPU), MJX rendered
env-steps/s (N x image size), the compile time of the whole suite, MuJoCo C + the new renderer on
1 and 2 cores, expert success per task (MJX and MuJoCo C), MJX vs MuJoCo C on a short rollout,
and the physics cost (contact pairs, solver settings on MuJoCo C).

  python benchmarks/sim.py --quick                  # CPU rehearsal: small N, few steps (minutes)
  python benchmarks/sim.py --platform gpu           # the GPU run: every stage, < 8 min on an H100

One env step = one 10 Hz control step: 25 physics substeps + IK + success predicate + the image.
Actions come from the scripted expert; MJX batches mix tasks (all suites cycled over the envs),
and every task of every suite runs through ONE compiled program per (N, image size).
Each stage has a time budget (--budget_s scales them); a row that would not fit is recorded as
skipped. The record (card, command, date, rows) is rewritten atomically after every row in
benchmarks/results/sim_<platform>[_quick].json, so a cut run keeps what it measured.
Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform as py_platform
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import sim_stages as S  # noqa: E402

# stage -> seconds (GPU run); --quick uses the same order with small sizes
BUDGET = {"render": 40, "compile": 90, "mjx": 180, "cpu": 40, "expert": 45, "agree": 15, "physics": 20}
STAGES = tuple(BUDGET)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default=None, help="default: gpu if jax sees one")
    p.add_argument("--quick", action="store_true", help="small N and few steps (the CPU rehearsal)")
    p.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    p.add_argument("--budget_scale", type=float, default=1.0, help="multiply every stage budget")
    p.add_argument("--n", type=int, nargs="+", default=None, help="MJX env counts (gpu: 4096 1024 64 1)")
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="image sizes (64 128)")
    p.add_argument("--steps", type=int, default=None, help="timed control steps per MJX row (gpu 20)")
    p.add_argument("--expert_episodes", type=int, default=None, help="episodes per task in the expert stage")
    p.add_argument("--skip_mjx", action="store_true", help="no MJX stages (a CPU host too busy to compile MJX)")
    p.add_argument("--out", default=None)
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    q = a.quick
    a.n = a.n or ([2, 1] if q else [4096, 1024, 64, 1])
    a.sizes = a.sizes or ([16, 32] if q else [64, 128])
    a.steps = a.steps or (2 if q else 20)
    a.expert_episodes = a.expert_episodes or (2 if q else 16)
    if min(a.n) < 1 or a.steps < 1 or min(a.sizes) < 8:
        p.error("--n and --steps must be >= 1, --sizes >= 8")
    return a


class Recorder:
    """Holds the record and rewrites it (atomically) after every row."""

    def __init__(self, a, path):
        self.a, self.path, self.rows = a, path, []
        self.record = None

    def start(self, meta):
        self.record = dict(meta, rows=self.rows)
        self.old = []
        if self.path and os.path.exists(self.path):
            with open(self.path) as f:
                self.old = json.load(f)

    def add(self, row):
        self.rows.append(row)
        print(json.dumps(row), flush=True)
        self.flush()

    def flush(self):
        if not self.path:
            return
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(self.path), suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(self.old + [self.record], f, indent=1)
        os.replace(tmp, self.path)


def main(argv=None):
    a = parse_args(argv)
    import jax

    platform = a.platform or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    if platform == "cpu":
        from evla_jax.sim import xla_cpu

        xla_cpu.configure()
    import mujoco

    scale = a.budget_scale * (4.0 if (a.quick or platform == "cpu") else 1.0)
    out = None if a.no_write else (a.out or os.path.join(ROOT, "benchmarks", "results",
                                                         f"sim_{platform}{'_quick' if a.quick else ''}.json"))
    rec = Recorder(a, out)
    dev = jax.devices()[0]
    rec.start(dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                   command=" ".join([os.path.basename(sys.executable)] + sys.argv),
                   device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", cpu_count=os.cpu_count(),
                   host=py_platform.node(), jax=jax.__version__, mujoco=mujoco.__version__,
                   xla_flags=os.environ.get("XLA_FLAGS", ""), quick=a.quick, budgets={k: v * scale for k, v in BUDGET.items()}))
    S._PROGRAMS["steps"] = a.steps
    compiles = S._Compiles()
    t_all = time.perf_counter()
    mjx_ok = (platform == "gpu" or a.quick) and not a.skip_mjx
    for st in a.stages:
        t0 = time.perf_counter()
        b = BUDGET[st] * scale
        try:
            if st == "render":
                S.stage_render(a, rec, b)
            elif st == "compile" and mjx_ok:
                S.stage_compile(a, rec, b, compiles)
            elif st == "mjx" and mjx_ok:
                S.stage_mjx(a, rec, b, compiles)
            elif st == "cpu":
                S.stage_cpu(a, rec, b)
            elif st == "expert":
                S.stage_expert(a, rec, b, mjx_ok)
            elif st == "agree" and mjx_ok:
                S.stage_agree(a, rec, b)
            elif st == "physics":
                S.stage_physics(a, rec, b)
        except Exception as e:  # a failed stage is recorded; the others still run
            rec.add(dict(stage=st, error=f"{type(e).__name__}: {e}"[:500]))
        rec.add(dict(stage=st, what="stage_seconds", seconds=time.perf_counter() - t0, budget_s=b))
    rec.record["total_s"] = time.perf_counter() - t_all
    rec.flush()
    _table(rec.rows)
    if out:
        print(f"written: {out}")


def _table(rows):
    print(f"\n{'stage':8s} {'what':28s} {'N':>6s} {'img':>5s} {'env-steps/s':>12s} {'compile s':>10s}  note")
    for r in rows:
        if r.get("what") == "stage_seconds":
            continue
        eps = r.get("env_steps_per_s")
        print(f"{r['stage']:8s} {str(r.get('what', r.get('backend', ''))):28s} {str(r.get('n', '')):>6s} "
              f"{str(r.get('image_size', '')):>5s} {eps if eps is None else round(eps, 1)!s:>12s} "
              f"{str(round(r['compile_s'], 1)) if 'compile_s' in r else '':>10s}  "
              f"{ {k: v for k, v in r.items() if k in ('new_ms_cpu', 'old_ms_cpu', 'min_success', 'skipped', 'error', 'pairs', 'ms_cpu', 'max_eef_diff_m_first8')} or ''}")


if __name__ == "__main__":
    main()
