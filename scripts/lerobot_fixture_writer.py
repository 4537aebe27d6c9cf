"""Run inside a LeRobot venv (scripts/make_lerobot_fixtures.sh): write a tiny LeRobotDataset with
LeRobot's own writer, and record what LeRobot's own reader returns for every frame.

  python lerobot_fixture_writer.py write  --out=DIR [--fps=10]     # dataset + DIR.record.json
  python lerobot_fixture_writer.py record --root=DIR --record=FILE # LeRobot's reader on any dataset
  python lerobot_fixture_writer.py compare-export --root=DIR --record=FILE   # (this repo's env)

The dataset: 2 episodes x 10 frames, two 32 px cameras ("observation.images.front", ".wrist"),
each frame one flat colour (fixture_colour below) so that codec loss cannot hide a wrong frame;
7-dim state and action (6 joints + gripper) that are known functions of (episode, frame).
The record holds, per frame, LeRobotDataset(video_backend="pyav")'s item: numeric columns
exactly, each camera's per-channel mean in 0..255 (and the frame's min/max), and the task.
Imports lerobot only in `write` / `record`; this file is not imported by evla_jax or the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys

import numpy as np

EPISODES, FRAMES, SIZE = 2, 10, 32
TASKS = ("pick up the red cube", "put the cube in the box")
CAMERAS = ("observation.images.front", "observation.images.wrist")
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "wrist_yaw",
          "gripper")


def fixture_colour(camera: int, episode: int, frame: int):
    """RGB of one flat frame: distinct per (camera, episode, frame), inside video range 16..235."""
    return (40 + 15 * frame, 60 + 100 * episode, 200 - 120 * camera)


def fixture_numeric(episode: int, frame: int):
    t = float(frame)
    state = np.array([100 * episode + t, 0.5 * t, -t, np.sin(t), np.cos(t), 0.25 * episode, 10 * t],
                     np.float32)
    action = np.array([100 * episode + t + 1, 0.5 * t + 0.1, -t - 0.2, np.sin(t + 1), np.cos(t + 1),
                       0.25 * episode + 0.01, 10 * t + 5], np.float32)
    return state, action


def _features():
    video = {"dtype": "video", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]}
    vec = {"dtype": "float32", "shape": (len(JOINTS),), "names": list(JOINTS)}
    return {CAMERAS[0]: dict(video), CAMERAS[1]: dict(video), "observation.state": dict(vec),
            "action": dict(vec)}


def write(out: str, fps: int) -> None:
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    version = lerobot.__version__ if hasattr(lerobot, "__version__") else "?"
    if os.path.exists(out):
        shutil.rmtree(out)
    ds = LeRobotDataset.create(repo_id="evla/fixture", fps=fps, features=_features(), root=out,
                               robot_type="so101_style", use_videos=True)
    new_api = hasattr(ds, "finalize")  # 0.4+: frame["task"]; 0.3.x: add_frame(frame, task)
    for e in range(EPISODES):
        for t in range(FRAMES):
            state, action = fixture_numeric(e, t)
            frame = {"observation.state": state, "action": action}
            for c, cam in enumerate(CAMERAS):
                frame[cam] = np.full((SIZE, SIZE, 3), fixture_colour(c, e, t), np.uint8)
            if new_api:
                frame["task"] = TASKS[e]
                ds.add_frame(frame)
            else:
                ds.add_frame(frame, task=TASKS[e])
        ds.save_episode()
    if new_api:
        ds.finalize()
    for junk in ("images",):  # LeRobot's temporary PNG folder, if it left one
        shutil.rmtree(os.path.join(out, junk), ignore_errors=True)
    record(out, out.rstrip("/") + ".record.json", writer=f"lerobot {version}")


def record(root: str, path: str, writer: str = "") -> None:
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("evla/fixture", root=root, video_backend="pyav")
    with open(os.path.join(root, "meta", "info.json")) as f:
        info = json.load(f)
    cams = [k for k, v in info["features"].items() if v["dtype"] == "video"]
    frames = []
    for i in range(len(ds)):
        item = ds[i]
        row = {}
        for k, v in item.items():
            if k in cams:
                x = np.asarray(v, np.float64) * 255.0  # "C H W" float in 0..1
                row[k] = {"mean": x.mean(axis=(1, 2)).tolist(), "min": float(x.min()), "max": float(x.max()),
                          "shape": list(x.shape)}
            elif hasattr(v, "numpy"):
                a = v.numpy()
                row[k] = a.tolist() if a.ndim else a.item()
            else:
                row[k] = v
        frames.append(row)
    out = {"reader": f"lerobot {getattr(lerobot, '__version__', '?')} LeRobotDataset(video_backend='pyav')",
           "writer": writer, "codebase_version": info["codebase_version"], "fps": info["fps"],
           "tolerance_s": ds.tolerance_s, "num_frames": len(ds), "cameras": cams, "frames": frames}
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1)
    os.replace(tmp, path)
    print(f"recorded {len(ds)} frames of {root} ({info['codebase_version']}) -> {path}")


def compare_export(root: str, path: str) -> None:
    """LeRobot's record of our exported dataset == what our reader reads from it (this repo's env)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    from evla_jax.data.lerobot import LeRobotSource

    with open(path) as f:
        rec = json.load(f)
    src = LeRobotSource(root, wrist=len(rec["cameras"]) > 1)
    worst = 0.0
    rows = []
    for e in range(src.num_episodes):
        d = src.load(e)
        rows += [{k: v[t] for k, v in d.items()} for t in range(len(d["timestamp"]))]
    if len(rows) != rec["num_frames"]:
        raise SystemExit(f"LeRobot read {rec['num_frames']} frames, ours {len(rows)}")
    for ours, theirs in zip(rows, rec["frames"]):
        for key in ("action", "observation.state"):  # the columns our spec reads
            if key in theirs and not np.array_equal(np.float32(theirs[key]), ours[key]):
                raise SystemExit(f"frame {theirs['index']}: {key} differs: {theirs[key]} vs {ours[key]}")
        for cam in rec["cameras"]:
            d = np.abs(np.asarray(theirs[cam]["mean"]) - ours[cam].reshape(-1, 3).mean(0)).max()
            worst = max(worst, float(d))
    if worst > 2.0:
        raise SystemExit(f"camera means differ by up to {worst:.2f} levels between LeRobot and us")
    print(f"LeRobot's reader and ours agree on {len(rows)} exported frames "
          f"(numeric exact, camera means within {worst:.2f} levels)")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("cmd", choices=["write", "record", "compare-export"])
    p.add_argument("--out")
    p.add_argument("--root")
    p.add_argument("--record")
    p.add_argument("--fps", type=int, default=10)
    a = p.parse_args(argv)
    if a.cmd == "write":
        write(a.out, a.fps)
    elif a.cmd == "record":
        record(a.root, a.record)
    else:
        compare_export(a.root, a.record)


if __name__ == "__main__":
    main()
