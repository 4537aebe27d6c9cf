"""AdaHorizon (evla_jax/actions/adahorizon.py, the adahorizon ensembler, calibrate.py) against a
plain-Python transcription of the paper's Algorithm 1, hypothesis-generated chunks and call
sequences, and hand cases.

Chunks are drawn on a 1/256 grid and thresholds on a half-step grid of 7*256*threshold, so the
float32 (JAX) and float64 (Python) comparisons mad < threshold never tie: agreement is exact.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from evla_jax.actions import adahorizon as ada
from evla_jax.actions import ensemblers as ens
from evla_jax.actions import registry
from evla_jax.actions.calibrate import Calibrator, load_thresholds

T, D, B = 8, 7, 4
GRID = 256.0


# ----------------------------------------------------------------- Algorithm 1, transcribed


def algorithm1(
    cont, disc, state, threshold, replan_threshold, min_actions, max_replan_count, next_task_thresh
):
    """Paper Algorithm 1 line by line (1-based t). state = [replan_ctr, max_replan_ctr], mutated.
    Returns (horizon, mad)."""
    Tn = len(cont)
    Dn = len(cont[0])
    mad = [None] * (Tn + 1)
    for t in range(1, Tn + 1):
        mad[t] = sum(abs(float(cont[t - 1][d]) - float(disc[t - 1][d])) for d in range(Dn)) / Dn
    if any(mad[t] > replan_threshold for t in range(1, min_actions + 1)) and min_actions > 1:
        state[0] += 1
    state[1] = max(state[1], state[0])
    if state[1] >= max_replan_count and state[0] >= next_task_thresh:
        return Tn, mad[1:]
    mad_mask = [None] + [mad[t] < threshold for t in range(1, Tn + 1)]
    horizon = min_actions
    for t in range(min_actions + 1, Tn + 1):
        if not mad_mask[t]:
            break
        horizon = t
    return horizon, mad[1:]


# ----------------------------------------------------------------- jitted functions (compiled once)

_batched = jax.jit(jax.vmap(ada.adahorizon, in_axes=(0, 0, 0, 0)))
_single = jax.jit(ada.adahorizon)


def _cfg(thr=0.03, rthr=0.06, min_actions=4, max_replan_count=8, next_task_thresh=2):
    return ada.AdaHorizonConfig(
        np.float32(thr),
        np.float32(rthr),
        np.int32(min_actions),
        np.int32(max_replan_count),
        np.int32(next_task_thresh),
    )


def _state(ctr=0, mx=0):
    return ada.AdaHorizonState(np.int32(ctr), np.int32(mx))


def _run(cont, disc, state=None, cfg=None):
    out, s = _single(np.float32(cont), np.float32(disc), state or _state(), cfg or _cfg())
    return int(out.horizon), np.asarray(out.mad), (int(s.replan_ctr), int(s.max_replan_ctr)), out


# ----------------------------------------------------------------- strategies

half_grid_threshold = st.integers(0, 200).map(lambda h: (h + 0.5) / (D * GRID))


@st.composite
def chunk_pair(draw):
    """cont on a 1/256 grid; disc = cont + per-step-capped deltas so mads land near 0.03 / 0.06."""
    cont = draw(hnp.arrays(np.int32, (T, D), elements=st.integers(-256, 256)))
    raw = draw(hnp.arrays(np.int32, (T, D), elements=st.integers(-24, 24)))
    cap = np.asarray(draw(st.lists(st.sampled_from([0, 2, 8, 12, 24]), min_size=T, max_size=T)))
    delta = np.clip(raw, -cap[:, None], cap[:, None])
    return (cont / GRID).astype(np.float32), ((cont + delta) / GRID).astype(np.float32)


env_case = st.tuples(
    chunk_pair(),
    st.one_of(st.just(0.03), half_grid_threshold),  # threshold
    st.one_of(st.just(0.06), half_grid_threshold),  # replan_threshold
    st.integers(1, T),  # min_actions
    st.integers(0, 9),  # max_replan_count
    st.integers(0, 3),  # next_task_thresh
    st.integers(0, 9),  # replan_ctr before the call
    st.integers(0, 9),  # extra on top for max_replan_ctr (max >= ctr)
)


@settings(max_examples=40, deadline=None)
@given(st.lists(env_case, min_size=B, max_size=B))
def test_jitted_vmapped_matches_algorithm1(cases):
    cont = np.stack([c[0][0] for c in cases])
    disc = np.stack([c[0][1] for c in cases])
    cfg = ada.AdaHorizonConfig(
        threshold=np.float32([c[1] for c in cases]),
        replan_threshold=np.float32([c[2] for c in cases]),
        min_actions=np.int32([c[3] for c in cases]),
        max_replan_count=np.int32([c[4] for c in cases]),
        next_task_thresh=np.int32([c[5] for c in cases]),
    )
    state = ada.AdaHorizonState(
        np.int32([c[6] for c in cases]), np.int32([c[6] + c[7] for c in cases])
    )
    out, new = _batched(cont, disc, state, cfg)
    for b, (_, thr, rthr, mina, mrc, ntt, ctr, extra) in enumerate(cases):
        ref_state = [ctr, ctr + extra]
        h, mad = algorithm1(cont[b], disc[b], ref_state, thr, rthr, mina, mrc, ntt)
        assert int(out.horizon[b]) == h
        assert [int(new.replan_ctr[b]), int(new.max_replan_ctr[b])] == ref_state
        np.testing.assert_allclose(np.asarray(out.mad[b]), mad, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(np.asarray(out.actions[b]), disc[b])


# ----------------------------------------------------------------- hand cases (Algorithm 1 defaults)


def _chunk(mads_per_step):
    """cont = 0, disc = the step's mad in every dim (so mean |diff| = that mad)."""
    cont = np.zeros((T, D), np.float32)
    disc = np.repeat(np.float32(mads_per_step)[:, None], D, axis=1)
    return cont, disc


def test_full_agreement_executes_all_8():
    h, mad, ctr, _out = _run(*_chunk([0.0] * T))
    assert h == 8 and ctr == (0, 0)
    np.testing.assert_array_equal(mad, np.zeros(T))


def test_first_disagreement_at_step_6_executes_5():
    # 1-based step 6 is 0-based index 5; later agreement does not extend past the break.
    h, _, ctr, _ = _run(*_chunk([0, 0, 0, 0, 0, 0.05, 0, 0]))
    assert h == 5 and ctr == (0, 0)


def test_disagreement_in_first_4_executes_4_and_counts_a_replan():
    h, _, ctr, _ = _run(*_chunk([0.0, 0.1, 0, 0, 0.1, 0, 0, 0]))
    assert h == 4 and ctr == (1, 1)
    # Disagreement only inside the first 4 does not stop the prefix (the loop starts at 5).
    h, _, ctr, _ = _run(*_chunk([0.0, 0.1, 0, 0, 0, 0, 0, 0]), state=_state(3, 5))
    assert h == 8 and ctr == (4, 5)


def test_counter_rule_returns_whole_chunk():
    bad = _chunk([0.1] * T)  # every mad > replan_threshold: horizon rule alone would give 4
    h, _, ctr, out = _run(*bad, state=_state(7, 7))  # -> replan_ctr 8 >= 2, max 8 >= 8
    assert h == 8 and ctr == (8, 8)
    np.testing.assert_array_equal(np.asarray(out.actions), bad[1])
    s = ada.reset_episode(ada.AdaHorizonState(np.int32(ctr[0]), np.int32(ctr[1])))
    h, _, ctr, _ = _run(*bad, state=s)  # new episode: ctr 0 -> 1 < next_task_thresh 2
    assert h == 4 and ctr == (1, 8)
    h, _, ctr, _ = _run(*bad, state=_state(*ctr))  # ctr 2 >= 2 and max 8: whole chunk again
    assert h == 8 and ctr == (2, 8)
    h, _, ctr, _ = _run(*bad, state=_state(1, 7))  # max = max(7, 2) = 7 < 8: no whole chunk
    assert h == 4 and ctr == (2, 7)


def test_boundaries_are_strict_and_min_actions_one_never_replans():
    cfg = _cfg(thr=0.25, rthr=0.5)
    # mad == threshold stops the horizon (mad < threshold); mad == replan_threshold is no replan.
    h, mad, ctr, _ = _run(*_chunk([0.5, 0, 0, 0, 0, 0.25, 0, 0]), cfg=cfg)
    assert mad[5] == np.float32(0.25) and h == 5 and ctr == (0, 0)
    h, _, ctr, _ = _run(*_chunk([0.6] * T), cfg=_cfg(min_actions=1))
    assert h == 1 and ctr == (0, 0)


def test_reset_episode_and_task():
    s = _state(3, 7)
    e, t = ada.reset_episode(s), ada.reset_task(s)
    assert (int(e.replan_ctr), int(e.max_replan_ctr)) == (0, 7)
    assert (int(t.replan_ctr), int(t.max_replan_ctr)) == (0, 0)


def test_threshold_grid_vmaps():
    cont, disc = _chunk([0, 0, 0, 0, 0.01, 0.02, 0.04, 0.08])
    grid = jnp.asarray([0.005, 0.015, 0.03, 0.05, 0.1], jnp.float32)

    def h(thr):
        return ada.adahorizon(cont, disc, _state(), dataclasses.replace(_cfg(), threshold=thr))[
            0
        ].horizon

    got = np.asarray(jax.jit(jax.vmap(h))(grid))
    ref = [algorithm1(cont, disc, [0, 0], float(g), 0.06, 4, 8, 2)[0] for g in grid]
    assert got.tolist() == ref == [4, 5, 6, 7, 8]


def test_bad_inputs_raise():
    c, s = np.zeros((T, D)), _state()
    with pytest.raises(ValueError, match="must be >= 0"):
        ada.adahorizon(c, c, s, ada.AdaHorizonConfig(threshold=np.float32([0.1, -0.1])))
    with pytest.raises(ValueError, match="min_actions=0 must be >= 1"):
        ada.adahorizon(c, c, s, ada.AdaHorizonConfig(min_actions=0))
    with pytest.raises(ValueError, match="non-negative integer"):
        registry.get_ensembler("adahorizon", max_replan_count=2.5)
    # pytree utilities rebuild the config with placeholder leaves: that must not raise
    jax.tree_util.tree_map(lambda x: 0, ada.AdaHorizonConfig())
    with pytest.raises(ValueError, match="exceeds the chunk length"):
        ada.adahorizon(np.zeros((3, D)), np.zeros((3, D)), _state(), ada.AdaHorizonConfig())
    with pytest.raises(ValueError, match=r"\(T, D\)"):
        ada.adahorizon(np.zeros((2, T, D)), np.zeros((2, T, D)), _state())


# ----------------------------------------------------------------- sequences through the ensembler

_SEQ_CFGS = [{}, {"max_replan_count": 2, "next_task_thresh": 1}]
_SEQ_ENS = [registry.get_ensembler("adahorizon", **c) for c in _SEQ_CFGS]
_SEQ_FNS = [(jax.jit(e.step), jax.jit(e.reset), jax.jit(e.reset_task)) for e in _SEQ_ENS]
_NB = 3

event = st.sampled_from(["query", "query", "query", "idle", "episode", "task"])


@settings(max_examples=25, deadline=None)
@given(
    cfg_i=st.integers(0, 1),
    thresholds=st.lists(
        st.tuples(half_grid_threshold, half_grid_threshold), min_size=_NB, max_size=_NB
    ),
    calls=st.lists(
        st.tuples(
            st.lists(event, min_size=_NB, max_size=_NB),
            st.lists(chunk_pair(), min_size=_NB, max_size=_NB),
        ),
        min_size=1,
        max_size=10,
    ),
)
def test_ensembler_call_sequences_match_algorithm1(cfg_i, thresholds, calls):
    step, reset, reset_task = _SEQ_FNS[cfg_i]
    c = ada.AdaHorizonConfig(**_SEQ_CFGS[cfg_i])
    thr = np.float32([t[0] for t in thresholds])
    rthr = np.float32([t[1] for t in thresholds])
    state = ens.with_thresholds(_SEQ_ENS[cfg_i].init(_NB), thr, rthr)
    ref = [[0, 0] for _ in range(_NB)]
    for events, chunks in calls:
        ev = np.asarray(events)
        state = reset(state, ev == "episode")
        state = reset_task(state, ev == "task")
        cont = np.stack([p[0] for p in chunks])
        disc = np.stack([p[1] for p in chunks])
        state, out = step(state, ens.ChunkPrediction(cont, disc), ev == "query")
        for b in range(_NB):
            if ev[b] == "episode":
                ref[b][0] = 0
            elif ev[b] == "task":
                ref[b] = [0, 0]
            elif ev[b] == "query":
                h, _ = algorithm1(
                    cont[b],
                    disc[b],
                    ref[b],
                    float(thr[b]),
                    float(rthr[b]),
                    c.min_actions,
                    c.max_replan_count,
                    c.next_task_thresh,
                )
                assert int(out.horizon[b]) == h
            if ev[b] != "query":
                assert int(out.horizon[b]) == 0
            assert [
                int(state.counters.replan_ctr[b]),
                int(state.counters.max_replan_ctr[b]),
            ] == ref[b]


# ----------------------------------------------------------------- calibrator


def _percentile(xs, p):
    """Linear-interpolation percentile by hand (NumPy's default method)."""
    xs = sorted(xs)
    pos = (len(xs) - 1) * p / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def test_calibrator_percentiles_of_successful_episodes(tmp_path):
    cal = Calibrator()
    rng = np.random.default_rng(0)
    ep1, ep2 = rng.uniform(0, 0.1, (5, T)), rng.uniform(0, 0.1, (3, T))
    cal.add_episode("a", ep1, success=True)
    cal.add_episode("a", np.full((4, T), 9.0), success=False)  # failures are ignored
    cal.add_episode("a", ep2, success=True)
    cal.add_episode("b", np.arange(101.0), success=True)
    table = cal.thresholds()
    allm = list(ep1.ravel()) + list(ep2.ravel())
    assert table["a"] == pytest.approx((_percentile(allm, 75), _percentile(allm, 90)))
    assert table["b"] == pytest.approx((75.0, 90.0))
    thr, rthr = cal.per_env(["b", "unseen", "a"])
    np.testing.assert_allclose(thr, [75.0, 0.03, table["a"][0]], rtol=1e-6)
    np.testing.assert_allclose(rthr, [90.0, 0.06, table["a"][1]], rtol=1e-6)
    path = tmp_path / "calib.json"
    cal.save(str(path))
    back = load_thresholds(str(path))
    assert sorted(back) == ["a", "b"]  # pytest.approx takes no nested dicts (pytest >= 9.2): per task
    for task in ("a", "b"):
        assert back[task] == pytest.approx(table[task], rel=1e-12)  # JSON keeps the float64 values
    assert json.loads(path.read_text())["tasks"]["a"]["episodes"] == 2
    state = ens.with_thresholds(registry.get_ensembler("adahorizon").init(3), thr, rthr)
    np.testing.assert_allclose(np.asarray(state.threshold), thr)


def test_calibrator_min_episodes_and_bad_input():
    cal = Calibrator(min_episodes=2)
    cal.add_episode("a", [0.01, 0.02], success=True)
    assert cal.thresholds() == {}
    with pytest.raises(ValueError, match="NaN"):
        cal.add_episode("a", [0.01, float("nan")], success=True)
    with pytest.raises(ValueError, match="percentile"):
        Calibrator(threshold_pct=120)
