"""The asynchronous queue's rules (evla_jax/actions/async_queue.py) against hand-computed cases:
alignment, AdaHorizon's horizon counted from arrival, the seam cross-fade, the age bound, holds,
and whole timelines of sync and async requests with a modelled latency."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions import async_queue as A

K = 8


def _queue_with(old_pose, qlen, qpos, since, obs_tick, fade=2, max_age=16, D=2):
    """One env, D = 2 (pose, gripper): old queue actions [old_pose[i], 0], a request pending."""
    q = A.init(1, K, D, lead=2, latency=2, max_age=max_age, fade_steps=fade)
    acts = np.zeros((1, K, D), np.float32)
    acts[0, :, 0] = old_pose
    q = q.__class__(**{**q.__dict__, "actions": jnp.asarray(acts), "qlen": jnp.array([qlen], jnp.int32),
                       "qpos": jnp.array([qpos], jnp.int32), "pending": jnp.array([True]),
                       "since": jnp.array([since], jnp.int32), "obs_tick": jnp.array([obs_tick], jnp.int32)})
    return q


def _new_chunk(D=2):
    c = np.zeros((1, K, D), np.float32)
    c[0, :, 0] = 100 + np.arange(K)
    c[0, :, 1] = 1.0  # gripper open in the new chunk, closed (0) in the old one
    return jnp.asarray(c)


def test_alignment_horizon_from_arrival_and_seam_hand_case():
    # old queue 10..17 with horizon 6, 3 executed: 13, 14, 15 left. The new chunk 100..107
    # (horizon 5) was planned 2 executed actions ago: drop 100, 101; queue 5 actions from 102.
    q = _queue_with(10 + np.arange(K), qlen=6, qpos=3, since=2, obs_tick=5)
    q, info = A.receive(q, jnp.array([True]), _new_chunk(), jnp.array([5]), tick=7)
    assert bool(info["accepted"][0]) and not bool(info["dropped"][0])
    assert int(q.qlen[0]) == 5 and int(q.qpos[0]) == 0 and not bool(q.pending[0])
    # F = min(2 fade steps, 3 old left, 5 new) = 2, weights on the new chunk 1/3, 2/3
    want = [2 / 3 * 13 + 1 / 3 * 102, 1 / 3 * 14 + 2 / 3 * 103, 104, 105, 106]
    np.testing.assert_allclose(np.asarray(q.actions[0, :5, 0]), want, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(q.actions[0, :5, 1]), 1.0)  # the gripper is never blended
    assert int(q.skipped[0]) == 2 and int(q.chunks[0]) == 1


def test_horizon_from_arrival_stops_at_the_chunk_end_and_fade_limits():
    # 5 elapsed, horizon 8: only 105, 106, 107 remain; the old queue is empty: no blending
    q = _queue_with(np.zeros(K), qlen=4, qpos=4, since=5, obs_tick=0)
    q, _ = A.receive(q, jnp.array([True]), _new_chunk(), jnp.array([8]), tick=5)
    assert int(q.qlen[0]) == 3
    np.testing.assert_array_equal(np.asarray(q.actions[0, :3, 0]), [105, 106, 107])
    # fade_steps = 0: a hard switch even with old actions left
    q = _queue_with(10 + np.arange(K), qlen=8, qpos=2, since=0, obs_tick=0, fade=0)
    q, _ = A.receive(q, jnp.array([True]), _new_chunk(), jnp.array([4]), tick=1)
    np.testing.assert_array_equal(np.asarray(q.actions[0, :4, 0]), [100, 101, 102, 103])
    # one old action left: F = 1, weight 1/2
    q = _queue_with(10 + np.arange(K), qlen=8, qpos=7, since=1, obs_tick=0, fade=3)
    q, _ = A.receive(q, jnp.array([True]), _new_chunk(), jnp.array([8]), tick=2)
    np.testing.assert_allclose(np.asarray(q.actions[0, :3, 0]), [(17 + 101) / 2, 102, 103])
    # horizon 0 from the ensembler still queues one action (as the sync evaluator does)
    q = _queue_with(np.zeros(K), qlen=0, qpos=0, since=0, obs_tick=0)
    q, _ = A.receive(q, jnp.array([True]), _new_chunk(), jnp.array([0]), tick=0)
    assert int(q.qlen[0]) == 1


def test_stale_and_fully_elapsed_chunks_are_dropped():
    for since, tick, max_age, dropped in [(0, 16, 16, False), (0, 17, 16, True), (8, 3, 16, True), (7, 3, 16, False)]:
        q = _queue_with(10 + np.arange(K), qlen=6, qpos=3, since=since, obs_tick=0, max_age=max_age)
        q2, info = A.receive(q, jnp.array([True]), _new_chunk(), jnp.array([8]), tick=tick)
        assert bool(info["dropped"][0]) == dropped, (since, tick)
        assert not bool(q2.pending[0])  # answered either way: a new request may follow
        if dropped:  # the old queue goes on untouched
            np.testing.assert_array_equal(np.asarray(q2.actions), np.asarray(q.actions))
            assert int(q2.qlen[0]) == 6 and int(q2.qpos[0]) == 3 and int(q2.dropped[0]) == 1
    # a receive for an env with nothing pending changes nothing
    q = _queue_with(10 + np.arange(K), qlen=6, qpos=3, since=0, obs_tick=0)
    q = q.__class__(**{**q.__dict__, "pending": jnp.array([False])})
    q2, info = A.receive(q, jnp.array([True]), _new_chunk(), jnp.array([8]), tick=1)
    assert not bool(info["accepted"][0]) and int(q2.qlen[0]) == 6


def test_pop_holds_without_a_fresh_action():
    q = A.init(3, K, 3)
    acts = jnp.asarray(np.arange(3 * K * 3, dtype=np.float32).reshape(3, K, 3))
    q = q.__class__(**{**q.__dict__, "actions": acts, "qlen": jnp.array([1, 1, 1], jnp.int32)})
    active = jnp.array([True, True, False])
    q, a0, f0 = A.pop(q, active)  # envs 0, 1 execute their one action; env 2 is done: idle zeros
    np.testing.assert_array_equal(np.asarray(f0), [True, True, False])
    np.testing.assert_array_equal(np.asarray(a0[:2]), np.asarray(acts[:2, 0]))
    np.testing.assert_array_equal(np.asarray(a0[2]), 0.0)
    q, a1, f1 = A.pop(q, active)  # queue empty: hold = zero pose delta, the last gripper command
    assert not np.asarray(f1).any()
    np.testing.assert_array_equal(np.asarray(a1[:2]), [[0, 0, acts[0, 0, 2]], [0, 0, acts[1, 0, 2]]])
    np.testing.assert_array_equal(np.asarray(q.ticks), [2, 2, 0])
    np.testing.assert_array_equal(np.asarray(q.fresh), [1, 1, 0])
    _, a2, _ = A.pop(q, active, absolute=True)  # absolute poses hold the last executed pose
    np.testing.assert_array_equal(np.asarray(a2[:2]), np.asarray(acts[:2, 0]))


@jax.jit
def _tick(q, t, done_count, horizon):
    q, _ = A.deliver_due(q, t, gripper_dim=None)
    need = A.wants_chunk(q, jnp.array([True]))
    chunk = (done_count + jnp.arange(K, dtype=jnp.float32))[None, :, None]
    q = A.request(q, need, t, chunk, horizon[None])
    q, _ = A.deliver_due(q, t, gripper_dim=None)
    return A.pop(q, jnp.array([True]), gripper_dim=None)


def _timeline(lead, latency, horizon, T, fade=2, max_age=16):
    """Drive the pure functions as the evaluator does, with a consistent predictor: the chunk
    from an observation after s executed actions plans the values s, s+1, ... (so a correct
    alignment executes 0, 1, 2, ... and the seam blends equal values). Returns the executed
    value per tick (None = hold)."""
    q = A.init(1, K, 1, lead=lead, latency=latency, max_age=max_age, fade_steps=fade)
    done_count, out = 0, []
    for t in range(T):
        q, a, fresh = _tick(q, jnp.int32(t), jnp.float32(done_count), jnp.int32(horizon))
        if bool(fresh[0]):
            out.append(float(a[0, 0]))
            done_count += 1
        else:
            out.append(None)
    return out, q


def test_sync_and_async_timelines_hand_computed():
    H = None
    # sync (lead 0), latency 2, horizon 4: hold 2 ticks for each chunk
    got, q = _timeline(lead=0, latency=2, horizon=4, T=12)
    assert got == [H, H, 0, 1, 2, 3, H, H, 4, 5, 6, 7]
    assert int(q.skipped[0]) == 0  # the arm waited: nothing of a chunk elapsed
    # async (lead = latency = 2): only the first chunk is waited for; later ones arrive in time
    got, q = _timeline(lead=2, latency=2, horizon=4, T=12)
    assert got == [H, H] + list(range(10))
    assert int(q.skipped[0]) == 2 * (int(q.chunks[0]) - 1)  # two actions elapsed per later chunk
    # latency 0: sync and async are the same synchronous queue
    assert _timeline(0, 0, 4, 10)[0] == _timeline(0, 0, 4, 10)[0] == list(range(10))
    # asking earlier than needed (lead 3 > latency 2) overlaps old and new: the seam blends
    # equal plans into the same values, so the executed sequence has no gap and no repeat
    got, q = _timeline(lead=3, latency=2, horizon=5, T=20)
    assert got == [H, H] + list(range(18))
    # a latency longer than the chunk can cover (K - lead actions left at arrival): async keeps
    # up only with lead >= latency; with 4 ticks and horizon 4 it re-asks at every arrival
    got, _ = _timeline(lead=4, latency=4, horizon=8, T=16)
    assert got == [H] * 4 + list(range(12))


def test_too_old_chunks_are_dropped_in_a_timeline_and_the_arm_holds():
    # latency 3 but max_age 2: every chunk is dropped on arrival; nothing is ever executed
    got, q = _timeline(lead=0, latency=3, horizon=4, T=10, max_age=2)  # arrivals at 3, 6, 9
    assert got == [None] * 10 and int(q.dropped[0]) == 3 and int(q.chunks[0]) == 0


def test_jit_and_batched_envs_match_one_env_at_a_time():
    rng = np.random.default_rng(0)
    n = 5
    old = rng.normal(size=(n, K, 3)).astype(np.float32)
    new = rng.normal(size=(n, K, 3)).astype(np.float32)
    qpos, qlen = np.array([0, 2, 5, 8, 3]), np.array([4, 8, 6, 8, 3])
    since, h = np.array([0, 1, 2, 3, 9]), np.array([8, 4, 2, 1, 8])
    q = A.init(n, K, 3, fade_steps=np.array([0, 1, 2, 3, 2]))
    q = q.__class__(**{**q.__dict__, "actions": jnp.asarray(old), "qlen": jnp.asarray(qlen, jnp.int32),
                       "qpos": jnp.asarray(qpos, jnp.int32), "since": jnp.asarray(since, jnp.int32),
                       "pending": jnp.ones(n, bool)})
    got, info = jax.jit(A.receive)(q, jnp.ones(n, bool), jnp.asarray(new), jnp.asarray(h), jnp.int32(4))
    for b in range(n):  # plain NumPy per env, written from the module docstring's rules
        e = since[b]
        if e >= K:
            assert bool(info["dropped"][b])
            continue
        m = min(max(h[b], 1), K - e)
        r = qlen[b] - qpos[b]
        F = min([0, 1, 2, 3, 2][b], r, m)
        want = new[b, e:e + m].copy()
        for i in range(F):
            w = (i + 1) / (F + 1)
            want[i, :2] = (1 - w) * old[b, qpos[b] + i, :2] + w * new[b, e + i, :2]
        assert int(got.qlen[b]) == m
        np.testing.assert_allclose(np.asarray(got.actions[b, :m]), want, rtol=1e-6, atol=1e-6)


def test_settings_are_checked_and_ms_become_ticks():
    assert [A.ticks_of_ms(ms) for ms in (0, 50, 100, 200, 400)] == [0, 1, 1, 2, 4]
    assert A.ticks_of_ms(200, hz=20) == 4
    with pytest.raises(ValueError, match="whole control ticks"):
        A.init(2, K, 7, latency=1.5)
    with pytest.raises(ValueError, match=">= 0"):
        A.init(2, K, 7, lead=-1)
    with pytest.raises(ValueError, match="one value per env"):
        A.init(2, K, 7, latency=[1, 2, 3])
    with pytest.raises(ValueError, match="ms >= 0"):
        A.ticks_of_ms(-5)
