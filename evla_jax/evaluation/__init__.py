"""Evaluation in the arm's twin and in LIBERO: batch rollouts with action queues and ensemblers
(control.py, rollout.py), sweeps (sweep.py), reports (report.py), policies (policy.py), the
LIBERO runner (libero.py). Entry points:

  evaluate(policy, suite, ensembler, episodes_per_task, num_envs, seed, out_dir) -> dict   (below)
  evaluate_checkpoint(checkpoint_dir, ...same...) -> dict        load_policy + evaluate (train.py)
  load_policy(checkpoint_dir) -> VLAPolicy; ExpertPolicy(); ZeroPolicy()                 (policy.py)

Imports are lazy so that `import evla_jax.evaluation` stays cheap. Nothing here trains or imports
evla_jax.training: checkpoints are restored through evla_jax.checkpoints. Import direction inside:
this file -> sweep -> rollout -> control (no cycles).
"""

from __future__ import annotations


def evaluate(policy, suite: str = "in_distribution", ensembler="adahorizon", episodes_per_task: int = 10,
             num_envs: int = 32, seed: int = 7, out_dir: str | None = None, *, backend: str = "auto",
             thresholds=None, max_steps: int | None = None, videos: int = 2, progress: bool = True,
             tasks=None, blind: bool = False) -> dict:
    """Evaluate `policy` on one suite with one or more ensemblers.

    policy: policy.Policy (load_policy(dir), ExpertPolicy(), ZeroPolicy()); suite: a sim suite
    name or its Table III alias ("in_distribution" = "real"); ensembler: a name,
    {"name": ..., **options}, or a list of them; thresholds: an AdaHorizon grid (floats) evaluated
    in the same batches; out_dir: the run folder for the reports (None: no files); backend:
    "cpu" | "mjx" | "auto" (rollout.py). Returns {"summary": markdown, "success_rate", "ci95",
    "per_cell", "records", "run_dir"}; "per_cell" maps "suite/ensembler" to
    {"success", "episodes", "rate", "ci95"}.

    blind=True also runs the blind control (policy.BlindPolicy: each image replaced by the one
    another layout of the same task shows) on the same episodes; its cells are labelled
    "<cell> (blind)" in the records and the report, and the result gains "blind":
    {"success_rate", "ci95", "per_cell"} ("success_rate" stays the seeing policy's)."""
    from evla_jax.evaluation import report, sweep
    from evla_jax.evaluation.policy import BlindPolicy

    ens = ensembler if isinstance(ensembler, (list, tuple)) else [ensembler]
    cells = sweep.make_cells(ens, thresholds)
    run = lambda p, v: sweep.run_sweep(p, [suite], cells, episodes_per_task=episodes_per_task,  # noqa: E731
                                       num_envs=num_envs, seeds=[seed], backend=backend, max_steps=max_steps,
                                       videos=v, progress=progress, tasks=tasks)
    result = run(policy, videos)
    seeing = list(result.records)
    if blind:
        result.records.extend(mark_blind(run(BlindPolicy(policy), 0).records))
    run_dir = report.write_report(out_dir, result) if out_dir else None

    def rates(records):
        table = report.summarize(records)
        k, n = sum(r["success"] for r in table.values()), sum(r["episodes"] for r in table.values())
        return table, k / max(n, 1), report.wilson(k, n)

    table, rate, ci = rates(seeing)
    out = {"summary": report.markdown(result.records), "success_rate": rate, "ci95": ci, "per_cell": table,
           "records": result.records, "run_dir": run_dir}
    if blind:
        btable, brate, bci = rates([r for r in result.records if r.get("blind")])
        out["blind"] = {"success_rate": brate, "ci95": bci, "per_cell": btable}
    return out


def mark_blind(records: list[dict]) -> list[dict]:
    """The blind control's records (a sweep of policy.BlindPolicy), labelled: cell "<cell> (blind)"
    and "blind": True, so that reports show them beside the seeing cells of the same episodes."""
    for r in records:
        r["cell"], r["blind"] = f"{r['cell']} (blind)", True
    return records


def load_policy(*args, **kw):
    from evla_jax.evaluation.policy import load_policy as _load

    return _load(*args, **kw)


def evaluate_checkpoint(checkpoint_dir: str, suite: str = "in_distribution", ensembler="adahorizon",
                        episodes_per_task: int = 10, num_envs: int = 32, seed: int = 7, out_dir=None,
                        step=None, **kw) -> dict:
    """The policy saved in `checkpoint_dir` (a run's workdir), evaluated with `evaluate`; the
    returned dict's "summary" is the markdown table of success rates with 95% intervals."""
    policy = load_policy(checkpoint_dir, step=step)
    return evaluate(policy, suite, ensembler, episodes_per_task, num_envs, seed, out_dir, **kw)
