"""Test-only probe for the kill tests (tests/faults/kill_train.py): when EVLA_PROBE_LOG is set,
train.py's process appends one line per phase change to that file ("<unix time> <event> [step]"),
with unbuffered O_APPEND writes that a kill -9 cannot leave half in a buffer.  Events:
fill-begin/end (a block of the shuffle buffer is built, or the loader's producer thread makes
a batch for its prefetch queue: episodes read, frames decoded), step-begin N (dispatch of micro-
step N), step-end N (its metrics row is written), save-begin/save-end N (the Checkpointer's save
call, asynchronous: the write goes on in the background after save-end), restore N.

It wraps library functions without changing what they compute; the kill script uses the lines
to aim its kills and to classify where each one landed.  Nothing in evla_jax imports this."""

import os
import time

_PATH = os.environ.get("EVLA_PROBE_LOG")

if _PATH:
    _fd = os.open(_PATH, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def mark(event, n=""):
        os.write(_fd, f"{time.time():.6f} {event} {n}\n".encode())

    def _install():
        import functools

        from evla_jax.data import loader, sampler
        from evla_jax import checkpoints
        from evla_jax.training import trainer

        build_block = sampler.DatasetStream._build

        @functools.wraps(build_block)
        def _build(self, *a, **k):
            mark("fill-begin")
            try:
                return build_block(self, *a, **k)
            finally:
                mark("fill-end")

        sampler.DatasetStream._build = _build

        make_batch = loader.DataIterator._make_batch  # the producer thread filling the prefetch queue

        @functools.wraps(make_batch)
        def _make_batch(self, *a, **k):
            mark("fill-begin")
            try:
                return make_batch(self, *a, **k)
            finally:
                mark("fill-end")

        loader.DataIterator._make_batch = _make_batch

        save = checkpoints.Checkpointer.save

        @functools.wraps(save)
        def _save(self, step, *a, **k):
            mark("save-begin", step)
            out = save(self, step, *a, **k)
            mark("save-end", step)
            return out

        checkpoints.Checkpointer.save = _save

        restore = checkpoints.Checkpointer.restore

        @functools.wraps(restore)
        def _restore(self, abstract_state, step=None):
            out = restore(self, abstract_state, step)
            mark("restore", int(out["state"].step))
            return out

        checkpoints.Checkpointer.restore = _restore

        build = trainer.build

        @functools.wraps(build)
        def _tbuild(*a, **k):
            built = build(*a, **k)
            step_fn, count = built.step_fn, [None]

            def counted(state, *args):
                if count[0] is None:
                    count[0] = int(state.step)
                count[0] += 1
                mark("step-begin", count[0])
                return step_fn(state, *args)

            built.step_fn = counted
            return built

        trainer.build = _tbuild

        real_open = open  # the metrics file: a row per step, written after its device_get

        def _opener(path, mode="r", *a, **k):
            f = real_open(path, mode, *a, **k)
            if str(path).endswith(trainer.METRICS_FILE) and "a" in mode:
                return _RowMarks(f)
            return f

        trainer.open = _opener  # module-level name lookup in trainer.run

    class _RowMarks:
        def __init__(self, f):
            self._f = f

        def write(self, text):
            n = self._f.write(text)
            self._f.flush()
            try:
                import json
                row = json.loads(text)
                if row.get("kind", "train") == "train":  # not the training hooks' rows
                    mark("step-end", row["step"])
            except Exception:
                pass
            return n

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

        def __getattr__(self, name):
            return getattr(self._f, name)

    _install()
