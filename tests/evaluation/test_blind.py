"""The blind control (evaluation/policy.py BlindPolicy, evaluate(..., blind=True)): each image is the
one another episode of the same task shows; a policy that ignores its images succeeds equally."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions.ensemblers import ChunkPrediction
from evla_jax.evaluation import evaluate
from evla_jax.evaluation.policy import BlindPolicy, ExpertPolicy, blind_permutation


def _perm_reference(task_id):
    """Plain Python: the next row after i (cyclically) with the same task id, else i."""
    n, out = len(task_id), []
    for i in range(n):
        j = next((((i + d) % n) for d in range(1, n) if task_id[(i + d) % n] == task_id[i]), i)
        out.append(j)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_permutation_matches_a_plain_python_reference(seed):
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, 4, size=int(rng.integers(1, 20)))
    got = np.asarray(jax.jit(blind_permutation)(jnp.asarray(ids))).tolist()
    assert got == _perm_reference(ids.tolist())
    for i, j in enumerate(got):  # never another task's image; another row wherever the task has one
        assert ids[j] == ids[i] and (j != i or (ids == ids[i]).sum() == 1)


class _ImageMean:
    """A policy whose every action is its image's mean: it reads the image and nothing else."""

    chunk_len, action_dim, needs_images, needs_wrist, image_size, action_mode = 2, 7, True, True, 8, "delta"
    name, cache_key = "mean", ("mean",)

    def bind(self, instructions):
        pass

    def batch_params(self, task, keys, backend):
        return ()

    def apply(self, params, obs, ctx):
        n = obs["image"].shape[0]
        m = obs["image"].reshape(n, -1).mean(-1) + 10 * obs["wrist_image"].reshape(n, -1).mean(-1)
        a = jnp.broadcast_to(m[:, None, None], (n, 2, 7))
        return ChunkPrediction(cont=a, disc=a, confidence=a)


def test_blind_policy_feeds_each_row_another_rows_images_of_its_task():
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.random((5, 8, 8, 3)), jnp.float32)
    wrist = jnp.asarray(rng.random((5, 8, 8, 3)), jnp.float32)
    ids = jnp.asarray([0, 1, 0, 0, 1])
    obs = {"image": img, "wrist_image": wrist, "proprio": jnp.zeros((5, 8))}
    ctx = {"task_id": ids, "t": jnp.int32(0), "env": jnp.arange(5)}
    inner = _ImageMean()
    seeing = np.asarray(inner.apply((), obs, ctx).cont[:, 0, 0])
    blind = np.asarray(BlindPolicy(inner).apply((), obs, ctx).cont[:, 0, 0])
    np.testing.assert_allclose(blind, seeing[[2, 4, 3, 0, 1]], rtol=1e-6)  # rows 0->2->3->0, 1->4->1
    assert BlindPolicy(inner).cache_key != inner.cache_key and BlindPolicy(inner).needs_images


class _SeeingExpert(ExpertPolicy):
    """The scripted expert's replay, but asking for images (rendered and swapped by the blind
    control) that it never reads."""

    needs_images = True
    image_size = 32


def test_a_policy_that_ignores_the_image_succeeds_equally_blind():
    r = evaluate(_SeeingExpert(), "real", "cont", episodes_per_task=3, num_envs=3, seed=5, videos=0,
                 progress=False, tasks=["pick_block_away"], backend="cpu", blind=True)
    seeing = {x["episode"]: x["success"] for x in r["records"] if not x.get("blind")}
    blind = {x["episode"]: x["success"] for x in r["records"] if x.get("blind")}
    assert len(seeing) == len(blind) == 3 and seeing == blind and all(seeing.values())
    assert r["success_rate"] == r["blind"]["success_rate"] == 1.0
    assert {x["cell"] for x in r["records"] if x.get("blind")} == {c + " (blind)" for c in
                                                                    {x["cell"] for x in r["records"] if not x.get("blind")}}
