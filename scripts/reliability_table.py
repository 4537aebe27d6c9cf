"""Re-make the table of bad inputs in docs/reliability.md: each case is run as the real command in
a subprocess (a fresh temporary folder per case), and its exit status, the number of lines it wrote
on stderr, its message, and whether it wrote or deleted anything are recorded.

    python scripts/reliability_table.py                 # prints the table and rewrites docs/reliability.md
    python scripts/reliability_table.py --print-only    # prints it only
    python scripts/reliability_table.py --only=export   # the cases whose id contains "export"

The fixtures the cases need (a checkpoint of the debug model's weights, a small exported policy, a
copy of the committed LeRobot fixture) are made here, in-process, with small sizes; nothing needs
a GPU, a download or a trained run. About 2-4 minutes on 2 CPU cores. The cases are data (CASES):
add a row there when a new bad input is found.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
LEROBOT = os.path.join(ROOT, "tests", "data", "fixtures", "lerobot", "v30")
MP4 = "videos/observation.images.front/chunk-000/file-000.mp4"
SO101 = ["train.py", "--config=configs/so101.py:debug"]


def lerobot_route(d):
    return f"--config.data.datasets=[('lerobot:{d}/ds', 1.0)]"


def _truncate(path, keep=0.5):
    data = open(path, "rb").read()
    open(path, "wb").write(data[:int(len(data) * keep)])


def _user_folder(d, name="mine"):
    os.makedirs(os.path.join(d, name, "sub"))
    open(os.path.join(d, name, "thesis.tex"), "w").write("years of work")
    open(os.path.join(d, name, "sub", "data.csv"), "w").write("1,2,3")
    return os.path.join(d, name)


def _lerobot(d, damage=None):
    shutil.copytree(LEROBOT, os.path.join(d, "ds"))
    if damage:
        damage(os.path.join(d, "ds"))


def _export_copy(fx, d, edit=None):
    dst = os.path.join(d, "policy")
    shutil.copytree(fx["export"], dst)
    if edit:
        edit(dst)
    return dst


def _manifest(key_path, value):
    def edit(folder):
        p = os.path.join(folder, "manifest.json")
        m = json.load(open(p))
        m[key_path[0]][key_path[1]] = value
        json.dump(m, open(p, "w"))
    return edit


def _flip_bit(name):
    def edit(folder):
        p = os.path.join(folder, name)
        b = bytearray(open(p, "rb").read())
        b[len(b) // 2] ^= 1
        open(p, "wb").write(bytes(b))
    return edit


def _ckpt_copy(fx, d, damage=True):
    dst = os.path.join(d, "run")
    shutil.copytree(fx["checkpoint"], dst)
    if damage:
        for p in glob.glob(os.path.join(dst, "checkpoints", "*", "state", "**", "manifest.ocdbt"), recursive=True):
            _truncate(p)
    return dst


# (id, what a user did, setup(fixtures, tmp) -> argv after `python`)
CASES = [
    ("train/config-missing", "--config names no file", lambda fx, d: ["train.py", f"--config={d}/nope.py"]),
    ("train/config-variant", "--config=configs/sim.py:bogus", lambda fx, d: ["train.py", "--config=configs/sim.py:bogus"]),
    ("train/override-unknown-field", "--config.train.nosuch=3",
     lambda fx, d: ["train.py", "--config=configs/sim.py:debug", "--config.train.nosuch=3"]),
    ("train/override-unknown-section", "--config.nosuchsection.x=3",
     lambda fx, d: ["train.py", "--config=configs/sim.py:debug", "--config.nosuchsection.x=3"]),
    ("train/override-bad-int", "--config.train.steps=abc",
     lambda fx, d: ["train.py", "--config=configs/sim.py:debug", "--config.train.steps=abc"]),
    ("train/override-bad-bool", "--config.data.augment=maybe",
     lambda fx, d: ["train.py", "--config=configs/sim.py:debug", "--config.data.augment=maybe"]),
    ("train/override-section", "--config.train=3 (a section given a value)",
     lambda fx, d: ["train.py", "--config=configs/sim.py:debug", "--config.train=3"]),
    ("train/override-list-syntax", "--config.data.datasets=\"[('x', 1.0\" (unclosed)",
     lambda fx, d: ["train.py", "--config=configs/sim.py:debug", "--config.data.datasets=[('x', 1.0"]),
    ("train/override-list-not-list", "--config.data.datasets=evla_sim_real (not a list)",
     lambda fx, d: ["train.py", "--config=configs/sim.py:debug", "--config.data.datasets=evla_sim_real"]),
    ("train/workdir-file", "--config.workdir= a file",
     lambda fx, d: (open(f"{d}/f", "w").close(), ["train.py", "--config=configs/sim.py:debug", f"--config.workdir={d}/f",
                                                  f"--config.data.data_dir={d}/data"])[1]),
    ("train/workdir-under-file", "--config.workdir= a path under a file",
     lambda fx, d: (open(f"{d}/f", "w").close(), ["train.py", "--config=configs/sim.py:debug",
                                                  f"--config.workdir={d}/f/run"])[1]),
    ("train/lerobot-info-json", "LeRobot dataset with a truncated meta/info.json",
     lambda fx, d: (_lerobot(d, lambda r: _truncate(f"{r}/meta/info.json")),
                    SO101 + [lerobot_route(d), f"--config.workdir={d}/run"])[1]),
    ("train/lerobot-parquet", "LeRobot dataset with a truncated data parquet",
     lambda fx, d: (_lerobot(d, lambda r: _truncate(f"{r}/data/chunk-000/file-000.parquet", 0.9)),
                    SO101 + [lerobot_route(d), f"--config.workdir={d}/run"])[1]),
    ("train/lerobot-episodes-parquet", "LeRobot dataset with a truncated meta/episodes parquet",
     lambda fx, d: (_lerobot(d, lambda r: _truncate(f"{r}/meta/episodes/chunk-000/file-000.parquet")),
                    SO101 + [lerobot_route(d), f"--config.workdir={d}/run"])[1]),
    ("train/lerobot-mp4", "LeRobot dataset with a truncated mp4 (opens, frames cut)",
     lambda fx, d: (_lerobot(d, lambda r: _truncate(f"{r}/{MP4}", 0.9)),
                    SO101 + [lerobot_route(d), f"--config.workdir={d}/run"])[1]),
    ("train/lerobot-mp4-missing", "LeRobot dataset with a video missing",
     lambda fx, d: (_lerobot(d, lambda r: os.remove(f"{r}/{MP4}")),
                    SO101 + [lerobot_route(d), f"--config.workdir={d}/run"])[1]),
    ("train/lerobot-not-a-dataset", "lerobot: entry naming a folder that is no dataset",
     lambda fx, d: SO101 + [f"--config.data.datasets=[('lerobot:{d}', 1.0)]", f"--config.workdir={d}/run"]),
    ("eval/episodes-zero", "eval.py --episodes_per_task=0", lambda fx, d: ["eval.py", "--policy=expert", "--episodes_per_task=0"]),
    ("eval/seeds-abc", "eval.py --seeds=abc", lambda fx, d: ["eval.py", "--policy=expert", "--seeds=abc"]),
    ("eval/num-envs-zero", "eval.py --num_envs=0", lambda fx, d: ["eval.py", "--policy=expert", "--num_envs=0"]),
    ("eval/thresholds", "eval.py --thresholds=0.1,high", lambda fx, d: ["eval.py", "--policy=expert", "--thresholds=0.1,high"]),
    ("eval/checkpoint-missing", "eval.py --checkpoint= a folder that does not exist",
     lambda fx, d: ["eval.py", f"--checkpoint={d}/no_run"]),
    ("eval/checkpoint-truncated", "eval.py on a truncated checkpoint",
     lambda fx, d: ["eval.py", f"--checkpoint={_ckpt_copy(fx, d)}", "--episodes_per_task=1", "--out", f"{d}/ev"]),
    ("export/overwrite-user-folder", "export --overwrite onto a user's folder (was: deleted it, exit 0)",
     lambda fx, d: ["-m", "evla_jax.export", f"--checkpoint={_ckpt_copy(fx, d, False)}", f"--out={_user_folder(d)}",
                    "--overwrite", "--platforms=cpu"]),
    ("export/overwrite-file", "export --overwrite onto a file",
     lambda fx, d: (open(f"{d}/notes.txt", "w").write("mine"),
                    ["-m", "evla_jax.export", f"--checkpoint={d}/x", f"--out={d}/notes.txt", "--overwrite"])[1]),
    ("export/out-exists", "export onto an existing folder without --overwrite",
     lambda fx, d: ["-m", "evla_jax.export", f"--checkpoint={d}/x", f"--out={_user_folder(d)}"]),
    ("export/ensembler-config-json", "export --ensembler-config='{bad'",
     lambda fx, d: ["-m", "evla_jax.export", f"--checkpoint={d}/x", f"--out={d}/o", "--ensembler-config={bad"]),
    ("export/ensembler-config-list", "export --ensembler-config='[1]'",
     lambda fx, d: ["-m", "evla_jax.export", f"--checkpoint={d}/x", f"--out={d}/o", "--ensembler-config=[1]"]),
    ("export/checkpoint-missing", "export --checkpoint= a folder that does not exist",
     lambda fx, d: ["-m", "evla_jax.export", f"--checkpoint={d}/no_run", f"--out={d}/o"]),
    ("export/checkpoint-truncated", "export a corrupt (truncated) checkpoint (was: 1,090 lines)",
     lambda fx, d: ["-m", "evla_jax.export", f"--checkpoint={_ckpt_copy(fx, d)}", f"--out={d}/o"]),
    ("hf-export/overwrite-user-folder", "weights.export_hf --overwrite onto a user's folder",
     lambda fx, d: ["-m", "evla_jax.weights.export_hf", f"--run={d}/x", f"--out={_user_folder(d)}", "--overwrite"]),
    ("run_arm/policy-missing", "run_arm.py --policy= a folder that does not exist",
     lambda fx, d: ["deploy/run_arm.py", f"--policy={d}/none"]),
    ("run_arm/serial-missing", "run_arm.py --robot=serial --port= no such port",
     lambda fx, d: ["deploy/run_arm.py", "--robot=serial", f"--port={d}/ttyACM9"]),
    ("run_arm/manifest-image-size", "export manifest edited: input_image_size=999 (was: 35-line shape error)",
     lambda fx, d: ["deploy/run_arm.py", f"--policy={_export_copy(fx, d, _manifest(('policy', 'input_image_size'), 999))}"]),
    ("run_arm/manifest-action-dim", "export manifest edited: action_dim=3",
     lambda fx, d: ["deploy/run_arm.py", f"--policy={_export_copy(fx, d, _manifest(('model', 'action_dim'), 3))}"]),
    ("run_arm/manifest-truncated", "export manifest truncated",
     lambda fx, d: ["deploy/run_arm.py", f"--policy={_export_copy(fx, d, lambda f: _truncate(f + '/manifest.json'))}"]),
    ("run_arm/params-bit-flip", "export weights with one bit flipped",
     lambda fx, d: ["deploy/run_arm.py", f"--policy={_export_copy(fx, d, _flip_bit('params.safetensors'))}"]),
    ("run_arm/hz-zero", "run_arm.py --hz=0", lambda fx, d: ["deploy/run_arm.py", "--hz=0"]),
    ("run_arm/max-steps-zero", "run_arm.py --max-steps=0", lambda fx, d: ["deploy/run_arm.py", "--max-steps=0"]),
    ("collect/unknown-task", "sim.collect --tasks=no_such_task",
     lambda fx, d: ["-m", "evla_jax.sim.collect", "--tasks=no_such_task", f"--out={d}/c", "--episodes=1"]),
]

# Bad inputs tried whose checks need a trained run or a signal; covered by the tests named.
BY_TESTS = [
    ("train/checkpoint-truncated", "resume a run whose newest checkpoint is truncated (was: a 1,800-character "
     "TensorStore message)", "0 (resumes from the newest complete step)",
     "stderr: `checkpoint step 2 in .../checkpoints is unreadable (...): skipped, using step 1, the newest complete "
     "one; it was moved to .../2.unreadable-<time>`", "tests/faults/test_checkpoint_steps.py (slow: the train.py run)"),
    ("train/ctrl-c", "Ctrl-C while compiling / training / twice", "130", "one line (what was saved)",
     "tests/test_entry_points.py"),
    ("lerobot/image-features", "LeRobot cameras stored as dtype \"image\" (was: refused)", "read",
     "frames equal to the video reader's", "tests/data/test_lerobot_faults.py"),
    ("readme/lerobot-route", "the README's LeRobot route with a list override (was: failed on every call)",
     "0", "trains", "tests/test_readme_commands.py"),
]


def make_fixtures(tmp: str) -> dict:
    """A checkpoint of the debug model's weights (train.py's layout) and a small export of it."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import numpy as np
    from flax import nnx

    from evla_jax import export as E
    from evla_jax.models.config import get_model_config
    from evla_jax.models.lora import trainable_filter
    from evla_jax.checkpoints import Checkpointer

    cfg = get_model_config("debug")
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    rng = np.random.default_rng(0)
    fill = lambda s: np.asarray(rng.normal(scale=0.3, size=s.shape), s.dtype)  # noqa: E731
    state = jax.tree_util.tree_map(fill, abstract)
    _, tr, fr = nnx.split(nnx.merge(graphdef, state), trainable_filter(cfg), ...)
    run = os.path.join(tmp, "fixture_run")
    ck = Checkpointer(os.path.join(run, "checkpoints"), async_save=False)
    stats = {"evla_sim_real": {"action": {"q01": [-0.02] * 6 + [0.0], "q99": [0.02] * 6 + [1.0],
                                          "mask": [True] * 6 + [False]},
                               "proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}}
    ck.save(2, {"trainable": tr, "frozen": fr}, config={"model": {"size": "debug", "overrides": {}}},
            dataset_statistics=stats, force=True)
    ck.close()
    out = os.path.join(tmp, "fixture_export")
    E.export_policy(graphdef, state, cfg, stats, None, out, platforms=("cpu",), serving_layout="fused")
    return {"checkpoint": run, "export": out}


def _files(folder):
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def run_case(case, fx, timeout=600):
    cid, what, setup = case
    d = tempfile.mkdtemp(prefix="evla_rel_")
    try:
        argv = setup(fx, d)
        before = {f: os.path.getsize(os.path.join(d, f)) for f in _files(d)}
        env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
        env.pop("EVLA_DEBUG", None)
        p = subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        after = {f: os.path.getsize(os.path.join(d, f)) for f in _files(d)}
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        msg = lines[-1] if lines else p.stdout.strip().splitlines()[-1:] or [""]
        msg = msg if isinstance(msg, str) else msg[0]
        for k, v in (fx or {}).items():
            msg = msg.replace(v, f"<{k}>")
        msg = msg.replace(d, "<tmp>").replace(ROOT + "/", "")
        changed = "unchanged" if before == after else (
            f"wrote {sorted(set(after) - set(before))[:2]}" if set(after) >= set(before) else
            f"DELETED {sorted(set(before) - set(after))[:2]}")
        return dict(id=cid, what=what, command="python " + " ".join(a.replace(d, "<tmp>") for a in argv),
                    rc=p.returncode, lines=len(lines), message=msg, files=changed)
    finally:
        shutil.rmtree(d, ignore_errors=True)


def table(rows) -> str:
    def cell(s):
        return str(s).replace("|", "\\|").replace("\n", " ")

    out = ["| case | what the user did | exit | stderr lines | message | their files |", "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| `{r['id']}` | {cell(r['what'])} | {r['rc']} | {r['lines']} | {cell(r['message'][:400])} | "
                   f"{r['files']} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--print-only", action="store_true")
    ap.add_argument("--only", default="", help="run only the cases whose id contains this")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "reliability.md"))
    a = ap.parse_args(argv)
    cases = [c for c in CASES if a.only in c[0]]
    with tempfile.TemporaryDirectory(prefix="evla_rel_fx_") as tmp:
        fx = make_fixtures(tmp)
        rows = []
        for c in cases:
            rows.append(run_case(c, fx))
            r = rows[-1]
            print(f"{r['id']}: exit {r['rc']}, {r['lines']} stderr lines, {r['files']}", flush=True)
    text = table(rows)
    print(text)
    if a.print_only or a.only:
        return 0
    extra = "\n".join(f"| `{i}` | {w} | {rc} | - | {m} | {t} |" for i, w, rc, m, t in BY_TESTS)
    with open(a.out) as f:
        doc = f.read()
    start, end = "<!-- table: scripts/reliability_table.py -->", "<!-- end of table -->"
    head, _, rest = doc.partition(start)
    _, _, tail = rest.partition(end)
    doc = (f"{head}{start}\n{text}\n\nChecked by tests instead (they need a trained run, a signal or a "
           f"positive result):\n\n| case | what the user did | exit | - | result | test |\n|---|---|---|---|---|---|\n"
           f"{extra}\n{end}{tail}")
    tmp_out = f"{a.out}.tmp-{os.getpid()}"
    with open(tmp_out, "w") as f:
        f.write(doc)
    os.replace(tmp_out, a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
