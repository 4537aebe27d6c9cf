"""Label replay (issue 16, section 1): do the expert's recorded actions, as training teaches
them, solve the tasks open-loop? A stage around evla_jax.evaluation.labels that runs small here
and full on a GPU.

  python experiments/labels/labels.py                          # CPU rehearsal: MJX, 1 task, 2 envs
  python experiments/labels/labels.py --full                   # GPU: MJX, every task of "real", 64 episodes
  python experiments/labels/labels.py --backend cpu --episodes 16 --tasks ""   # MuJoCo C, whole suite

Prints the per-task table (expert success, replay success per variant) and writes the report
with the machine, command and date to experiments/labels/results/labels_<backend>.json (atomically; a
--full run to labels_<backend>_full.json). Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="every task, 64 episodes per task, 64 envs")
    ap.add_argument("--backend", default="mjx", choices=("cpu", "mjx"))
    ap.add_argument("--suite", default="real")
    ap.add_argument("--tasks", default=None, help="comma-separated (default: open_drawer here, all with --full)")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--num_envs", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    tasks = args.tasks if args.tasks is not None else ("" if args.full else "open_drawer")
    episodes = args.episodes or (64 if args.full else 2)
    num_envs = args.num_envs or (64 if args.full else 2)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                   f"labels_{args.backend}{'_full' if args.full else ''}.json")

    import jax

    from evla_jax.evaluation import labels

    rep = labels.measure(args.suite, episodes, args.backend, num_envs, args.seed,
                         [t for t in tasks.split(",") if t] or None)
    dev = jax.devices()[0]
    rep.update(command=" ".join([os.path.basename(sys.executable)] + sys.argv),
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               machine=f"{platform.node()} {dev.platform} {getattr(dev, 'device_kind', '')} "
                       f"({os.cpu_count()} cores)")
    print(labels.markdown(rep))
    print(f"{rep['seconds']} s on {rep['machine']}")
    from benchmarks.common import write_record

    write_record(out, rep)
    return rep


if __name__ == "__main__":
    main()
