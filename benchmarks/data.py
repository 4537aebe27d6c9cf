"""Training-input throughput: batches per second from RLDS to the model's inputs.

  python benchmarks/data.py --platform cpu                      # here: fake LIBERO at 256 px
  python benchmarks/data.py --platform gpu --batches 200        # GPU host (augmentation on GPU)
  python benchmarks/data.py --data_dir /data/rlds --dataset libero_spatial_no_noops

Rows (batch 8, K=8, 224 px by default):
  loader                 make_dataset only: read, shuffle, chunk, decode JPEG, resize (host, TF)
  loader+transform       + PolicyTransform.train_batch without augmentation (normalize, bins,
                         tokenize, copy to device)
  loader+transform+aug   + the SPEC's augmentation in JAX on the device (0.9-area crop, colour)
  augment only           the jitted augmentation of one batch already on the device
  lerobot loader         the same episodes exported as a LeRobotDataset (v3.0, AV1 video;
                         evla_jax.data.export_lerobot) through the LeRobot source (data/lerobot.py:
                         parquet + PyAV decode of each episode's video, resize): compare with `loader`
  lerobot loader+transform  + PolicyTransform.train_batch without augmentation
Without --data_dir a LIBERO-layout dataset is written first (256 px JPEG primary + wrist images
with texture, so that JPEGs are about LIBERO's size). Prints a table and appends a record (card,
command, date, numbers) to benchmarks/results/data_<platform>.json. Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform as py_platform
import sys
import tempfile
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--data_dir", default=None, help="folder with real RLDS datasets (default: fake)")
    p.add_argument("--dataset", default="libero_spatial_no_noops")
    p.add_argument("--episodes", type=int, default=16, help="fake dataset: episodes")
    p.add_argument("--steps", type=int, default=60, help="fake dataset: steps per episode")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--chunk", type=int, default=8)
    p.add_argument("--image_size", type=int, default=224)
    p.add_argument("--wrist", action="store_true", help="also decode/augment the wrist image")
    p.add_argument("--shuffle_buffer", type=int, default=2000)
    p.add_argument("--batches", type=int, default=40, help="timed batches per case")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--no-lerobot", dest="lerobot", action="store_false",
                   help="skip the LeRobot rows (they export the dataset as a LeRobotDataset first)")
    p.add_argument("--out", default=None)
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if min(a.batch, a.chunk, a.batches, a.image_size) < 1:
        p.error("--batch, --chunk, --batches, --image_size must be >= 1")
    return a


def _fake_dataset(root, name, episodes, steps):
    import numpy as np

    from evla_jax.data.write import EpisodeWriter

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:256, 0:256]
    base = np.stack([xx, yy, (xx + yy) // 2], -1)
    with EpisodeWriter(root, name, 256, wrist=True) as w:
        for e in range(episodes):
            img = np.clip(base[None] + rng.integers(0, 24, (steps, 256, 256, 3)), 0, 255).astype(np.uint8)
            w.add_episode(dict(
                image=img, wrist_image=img[:, ::-1],
                state=rng.normal(size=(steps, 8)).astype(np.float32),
                joint_state=rng.normal(size=(steps, 7)).astype(np.float32),
                action=np.concatenate([rng.normal(0, 0.3, (steps, 6)),
                                       np.sign(rng.normal(size=(steps, 1)))], 1).astype(np.float32),
                language_instruction="put the black bowl on the plate"))


def main(argv=None):
    a = parse_args(argv)
    os.environ["JAX_PLATFORMS"] = {"cpu": "cpu", "gpu": "cuda"}[a.platform]
    import jax

    from evla_jax.actions.tokenizer import ByteTokenizer
    from evla_jax.data import augment as A
    from evla_jax.data.loader import make_dataset
    from evla_jax.data.statistics import compute_statistics
    from evla_jax.transforms import PolicyTransform

    tmp = None
    data_dir = a.data_dir
    if data_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="evla_data_bench_")
        data_dir = tmp.name
        t0 = time.perf_counter()
        _fake_dataset(data_dir, a.dataset, a.episodes, a.steps)
        print(f"wrote {a.episodes} x {a.steps} fake 256 px frames in {time.perf_counter() - t0:.1f} s")
    stats = compute_statistics(a.dataset, data_dir, progress=False)
    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", str(dev))

    def transform(augment):
        return PolicyTransform(image_size=a.image_size, chunk=a.chunk, action_dim=7, vocab_size=32000,
                               max_len=192, statistics=[stats], tokenizer=ByteTokenizer(),
                               augment=A.AugmentConfig() if augment else None, use_wrist=a.wrist)

    rows = []

    def timed(case, step):
        for _ in range(a.warmup):
            step()
        t0 = time.perf_counter()
        for _ in range(a.batches):
            step()
        dt = time.perf_counter() - t0
        rows.append(dict(case=case, batches_per_s=a.batches / dt, ms_per_batch=1e3 * dt / a.batches,
                         frames_per_s=a.batches * a.batch / dt))

    def loader():
        return make_dataset(a.dataset, data_dir, batch_size=a.batch, chunk=a.chunk, seed=0,
                            image_size=a.image_size, shuffle_buffer=a.shuffle_buffer, wrist=a.wrist)

    it = loader()
    timed("loader", lambda: next(it))
    it.close()
    for case, aug in (("loader+transform", False), ("loader+transform+aug", True)):
        it, tr = loader(), transform(aug)
        rng = [jax.random.key(0)]

        def step():
            rng[0], k = jax.random.split(rng[0])
            obs, tgt = tr.train_batch(next(it), k)
            jax.block_until_ready((obs, tgt))

        timed(case, step)
        it.close()
    if a.lerobot:
        from evla_jax.data.export_lerobot import export
        from evla_jax.data.mixture import make_lerobot_dataset
        from evla_jax.data.rlds import resolve_path
        from evla_jax.data.datasets import get_spec

        lr_dir = tempfile.TemporaryDirectory(prefix="evla_data_bench_lerobot_")
        t0 = time.perf_counter()
        root = export(resolve_path(data_dir, get_spec(a.dataset)), os.path.join(lr_dir.name, a.dataset))
        print(f"exported as a LeRobotDataset in {time.perf_counter() - t0:.1f} s")

        def lerobot_loader():
            return make_lerobot_dataset(root, batch_size=a.batch, chunk=a.chunk, seed=0, image_size=a.image_size,
                                        shuffle_buffer=a.shuffle_buffer, wrist=a.wrist)

        it = lerobot_loader()
        timed("lerobot loader", lambda: next(it))
        it.close()
        it, tr = lerobot_loader(), transform(False)
        rng = [jax.random.key(0)]

        def lr_step():
            rng[0], k = jax.random.split(rng[0])
            jax.block_until_ready(tr.train_batch(next(it), k))

        timed("lerobot loader+transform", lr_step)
        it.close()
        lr_dir.cleanup()
    batch = jax.device_put(next(loader())["image"])
    f = jax.jit(A.augment)
    timed("augment only", lambda: jax.block_until_ready(f(batch, jax.random.key(1))))

    print(f"\ndata pipeline on {a.platform} ({card}), {os.cpu_count()} host cores, batch {a.batch}, "
          f"K={a.chunk}, {a.image_size} px, wrist={a.wrist}, {a.batches} batches, jax {jax.__version__}, "
          f"load average {os.getloadavg()[0]:.1f}\n")
    hdr = f"{'case':26s} {'batches/s':>10s} {'ms/batch':>10s} {'frames/s':>10s}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['case']:26s} {r['batches_per_s']:10.2f} {r['ms_per_batch']:10.1f} {r['frames_per_s']:10.1f}")
    if tmp is not None:
        tmp.cleanup()
    if a.no_write:
        return rows
    out = a.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"data_{a.platform}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    record = dict(
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        command=" ".join([os.path.basename(sys.executable)] + sys.argv),
        platform=a.platform, card=card, jax=jax.__version__, host=py_platform.node(),
        cpus=os.cpu_count(), loadavg=list(os.getloadavg()), batch=a.batch, chunk=a.chunk,
        image_size=a.image_size, wrist=a.wrist,
        dataset=a.dataset if a.data_dir else f"fake {a.dataset} {a.episodes}x{a.steps} @256px",
        rows=rows,
    )
    from benchmarks.common import append_record

    append_record(out, record)
    return rows


if __name__ == "__main__":
    main()
