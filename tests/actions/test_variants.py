"""The ensembler variants (evla_jax/actions/variants.py) and the one registry of names
(registry.py): each against an independent plain-NumPy transcription over whole call sequences
(counters and resets included), properties (identical heads give the whole chunk; the normalized
rule does not care about the action units; the gripper judged on its own), shapes under jit,
and the config round trip (registry.build -> JSON -> rebuild) that export manifests rely on.
Every step is jitted once per configuration, batch 3.
"""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest

from evla_jax.actions import calibrate, registry
from evla_jax.actions import ensemblers as ens

K, D, B = 8, 7, 3
RNG = np.random.default_rng(40)
Q01 = np.concatenate([-RNG.uniform(0.005, 0.03, 6), [0.0]])
Q99 = np.concatenate([RNG.uniform(0.01, 0.03, 6), [1.0]])
ALL = np.ones((B,), bool)


def _pred(cont, disc):
    return ens.ChunkPrediction(np.asarray(cont, np.float32), np.asarray(disc, np.float32), None)


# ------------------------------------------------------------------ plain NumPy transcriptions


def ref_adahorizon_norm(cont, disc, ctr, thr, rthr, gthr, min_actions, max_replan_count, next_task_thresh):
    """One env, one call: Algorithm 1 on the normalized pose MAD plus the gripper flag."""
    half = (Q99[:-1] - Q01[:-1]) / 2.0
    T = len(cont)
    m = [float(np.mean(np.abs(cont[t, :-1] - disc[t, :-1]) / half)) for t in range(T)]
    grip = [gthr is not None and abs(float(cont[t, -1]) - float(disc[t, -1])) > gthr for t in range(T)]
    replan_ctr, max_ctr = ctr
    if min_actions > 1 and any(m[t] > rthr or grip[t] for t in range(min_actions)):
        replan_ctr += 1
    max_ctr = max(max_ctr, replan_ctr)
    h = min_actions
    for t in range(min_actions, T):
        if m[t] < thr and not grip[t]:
            h = t + 1
        else:
            break
    if max_ctr >= max_replan_count and replan_ctr >= next_task_thresh:
        h = T
    return h, (replan_ctr, max_ctr), m


def _episode(rng, n):
    """n calls of "B K D" chunk pairs whose pose disagreement straddles 0.01-0.3 normalized units
    and whose gripper heads sometimes disagree."""
    half = (Q99 - Q01) / 2.0
    out = []
    for _ in range(n):
        cont = rng.normal(size=(B, K, D)) * half * 0.5
        cont[..., -1] = rng.uniform(0, 1, (B, K))
        level = rng.choice([0.0, 0.01, 0.03, 0.06, 0.3], size=(B, K, 1))
        disc = cont + rng.normal(size=(B, K, D)) * level * half
        flip = rng.uniform(size=(B, K)) < 0.15
        disc[..., -1] = np.where(flip, 1.0 - np.round(cont[..., -1]), cont[..., -1] + rng.normal(size=(B, K)) * 0.05)
        out.append((cont.astype(np.float32), disc.astype(np.float32)))
    return out


CFGS = [  # adahorizon_norm options
    dict(threshold=0.03, replan_threshold=0.06, gripper_threshold=0.5),
    dict(threshold=0.1, replan_threshold=0.2, gripper_threshold=None, source="cont"),
    dict(threshold=0.05, replan_threshold=0.05, gripper_threshold=0.3, min_actions=2, max_replan_count=2,
         next_task_thresh=1),
]


@pytest.mark.parametrize("opts", CFGS)
def test_adahorizon_norm_matches_numpy_over_episodes(opts):
    e, _ = registry.build("adahorizon_norm", opts, q01=Q01, q99=Q99)
    step, reset = jax.jit(e.step), jax.jit(e.reset)
    full = {"min_actions": 4, "max_replan_count": 8, "next_task_thresh": 2, **opts}
    rng = np.random.default_rng(1)
    state = e.init(B)
    ctr = [(0, 0)] * B
    for episode in range(3):
        for cont, disc in _episode(rng, 6):
            query = rng.uniform(size=B) < 0.8
            state, out = step(state, _pred(cont, disc), query)
            for b in range(B):
                h, c, m = ref_adahorizon_norm(cont[b].astype(np.float64), disc[b].astype(np.float64), ctr[b],
                                              full["threshold"], full["replan_threshold"], full["gripper_threshold"],
                                              full["min_actions"], full["max_replan_count"], full["next_task_thresh"])
                np.testing.assert_allclose(np.asarray(out.mad[b]), m, rtol=2e-5, atol=1e-7)
                if query[b]:
                    assert int(out.horizon[b]) == h, (episode, b, h)
                    ctr[b] = c
                else:
                    assert int(out.horizon[b]) == 0
            np.testing.assert_array_equal(np.asarray(out.actions), cont if opts.get("source") == "cont" else disc)
            assert [tuple(int(x[b]) for x in (state.counters.replan_ctr, state.counters.max_replan_ctr))
                    for b in range(B)] == ctr
        done = np.array([True, episode % 2 == 0, False])
        state = reset(state, done)
        ctr = [(0, c[1]) if d else c for c, d in zip(ctr, done)]


@pytest.mark.parametrize("source", ["disc", "cont"])
def test_identical_heads_execute_the_whole_chunk_and_never_replan(source):
    e, _ = registry.build("adahorizon_norm", {"source": source, "threshold": 1e-6, "replan_threshold": 0.0},
                          q01=Q01, q99=Q99)
    step = jax.jit(e.step)
    state = e.init(B)
    for cont, _ in _episode(np.random.default_rng(2), 4):
        state, out = step(state, _pred(cont, cont), ALL)
        assert np.asarray(out.horizon).tolist() == [K] * B
        assert np.asarray(out.mad).max() == 0.0
    assert np.asarray(state.counters.replan_ctr).tolist() == [0] * B


def test_the_normalized_rule_ignores_the_action_units_where_the_papers_does_not():
    """Actions and statistics in mm instead of m: the same horizons for adahorizon_norm, the
    paper's raw-unit rule cuts differently."""
    cont, disc = _episode(np.random.default_rng(3), 1)[0]
    mm = np.array([1000.0] * 6 + [1.0], np.float32)
    horizons = []
    for scale in (np.ones(D, np.float32), mm):
        e, _ = registry.build("adahorizon_norm", {}, q01=Q01 * scale, q99=Q99 * scale)
        _, out = jax.jit(e.step)(e.init(B), _pred(cont * scale, disc * scale), ALL)
        horizons.append(np.asarray(out.horizon).tolist())
    assert horizons[0] == horizons[1]
    paper = registry.get_ensembler("adahorizon")
    raw = [np.asarray(jax.jit(paper.step)(paper.init(B), _pred(cont * s, disc * s), ALL)[1].horizon).tolist()
           for s in (np.ones(D, np.float32), mm)]
    assert raw[0] != raw[1]


def test_the_gripper_is_judged_on_its_own():
    """A gripper flip at step 5 (open vs closed) cuts the chunk at 5 with gripper_threshold 0.5
    and not at all with None; pose agreement everywhere. The paper's raw rule with its 0.03
    threshold cuts at the same flip: 1/7 of a flip is 0.14 > 0.03 (its gripper detector)."""
    cont = np.tile(((Q01 + Q99) / 2).astype(np.float32), (B, K, 1))
    cont[..., -1] = 1.0
    disc = cont.copy()
    disc[:, 5:, -1] = 0.0
    for gthr, want in ((0.5, 5), (None, K)):
        e, _ = registry.build("adahorizon_norm", {"gripper_threshold": gthr}, q01=Q01, q99=Q99)
        _, out = jax.jit(e.step)(e.init(B), _pred(cont, disc), ALL)
        assert np.asarray(out.horizon).tolist() == [want] * B
    paper = registry.get_ensembler("adahorizon")
    assert np.asarray(paper.step(paper.init(B), _pred(cont, disc), ALL)[1].horizon).tolist() == [5] * B


def test_thresholds_are_state_rows_like_the_papers():
    e, _ = registry.build("adahorizon_norm", {}, q01=Q01, q99=Q99)
    state = ens.with_thresholds(e.init(B), np.array([1e-6, 0.04, 0.06]), 10.0)
    cont, disc = _episode(np.random.default_rng(5), 1)[0]
    half = ((Q99 - Q01) / 2).astype(np.float32)
    disc = cont + np.float32(0.05) * half  # normalized pose MAD 0.05 at every step, gripper equal
    disc[..., -1] = cont[..., -1]
    _, out = jax.jit(e.step)(state, _pred(cont, disc), ALL)
    assert np.asarray(out.horizon).tolist() == [4, 4, 8]
    np.testing.assert_allclose(np.asarray(out.mad), 0.05, rtol=1e-4)


# ------------------------------------------------------------------ ACT / CogACT variants


def _history_reference(chunks, weight):
    """Step t, chunk step k: the predictions of step t+k by the chunks queried at q <= t (at most
    K of them, those with t + k - q < K), oldest first; weight(preds, ages) -> weights."""
    outs = []
    for t in range(len(chunks)):
        row = []
        for k in range(K):
            qs = [q for q in range(max(0, t + k - K + 1), t + 1)]
            preds = np.stack([chunks[q][t + k - q] for q in qs])
            w = weight(preds, np.array([t - q for q in qs]))
            row.append((w[:, None] * preds).sum(0) / w.sum())
        outs.append(np.stack(row))
    return outs


def _act_decay_weights(preds, ages):
    m = 0.99 / (K - 1)
    return np.exp(-m * np.arange(len(preds)))  # i = 0 the oldest


def _cogact_norm_weights(preds, ages):
    n = 2 * (preds[:, :-1] - Q01[:-1]) / (Q99[:-1] - Q01[:-1]) - 1
    ref = n[-1]
    cos = n @ ref / (np.linalg.norm(n, axis=1) * np.linalg.norm(ref) + 1e-7)
    return np.exp(1.0 * cos)


@pytest.mark.parametrize("name,weight,source", [("act_decay", _act_decay_weights, "cont"),
                                                ("act_decay", _act_decay_weights, "disc"),
                                                ("cogact_norm", _cogact_norm_weights, "cont")])
def test_per_step_variants_match_numpy_over_an_episode(name, weight, source):
    e, _ = registry.build(name, {"source": source}, q01=Q01, q99=Q99)
    step = jax.jit(e.step)
    rng = np.random.default_rng(6)
    n = 11
    half = (Q99 - Q01) / 2
    seq = [(rng.normal(size=(B, K, D)) * half + (Q01 + Q99) / 2).astype(np.float32) for _ in range(n)]
    state, got = e.init(B), []
    for c in seq:
        other = c + np.float32(3.0)
        state, out = step(state, _pred(c, other) if source == "cont" else _pred(other, c), ALL)
        assert np.asarray(out.horizon).tolist() == [1] * B
        got.append(np.asarray(out.actions))
    for b in range(B):
        want = _history_reference([s[b].astype(np.float64) for s in seq], weight)
        np.testing.assert_allclose(np.stack([g[b] for g in got]), np.stack(want), rtol=3e-5, atol=3e-7)


def test_the_new_weights_are_not_uniform_where_the_papers_are():
    """Over 8 stored predictions ACT's m = 0.01 spans 1.07 (a plain mean); act_decay e^0.99.
    CogACT's raw cosine of small deltas with the gripper at 1 is ~1 for every prediction: a
    prediction that reverses the pose motion still weighs as much as the newest; cogact_norm
    weighs it e^-2 of the newest."""
    assert math.exp(0.01 * 7) < 1.08
    assert math.exp(registry.V.act_decay_m(K) * (K - 1)) == pytest.approx(math.exp(0.99))
    mid = (Q01 + Q99) / 2
    newest = mid + (Q99 - Q01) * 0.3
    newest[-1] = 1.0
    reverse = mid - (Q99 - Q01) * 0.3
    reverse[-1] = 1.0
    raw = [np.dot(p, newest) / np.linalg.norm(p) / np.linalg.norm(newest) for p in (newest, reverse)]
    assert raw[1] > 0.9  # the gripper dominates the raw cosine
    w = _cogact_norm_weights(np.stack([reverse, newest]), None)
    assert w[0] / w[1] == pytest.approx(math.exp(-2.0), rel=1e-4)


# ------------------------------------------------------------------ registry, config round trip


def test_registry_is_the_one_list_of_names():
    from evla_jax.evaluation import evidence, evidence_report

    assert registry.PAPER_NAMES == ("cont", "ar", "adahorizon", "act_temporal", "cogact", "hybridvla")
    assert set(registry.PAPER_NAMES) < set(registry.NAMES)
    assert evidence.ENSEMBLERS == registry.PAPER_NAMES
    assert set(evidence_report.PAPER_IV) == set(registry.PAPER_NAMES)
    with pytest.raises(ValueError, match="unknown ensembler"):
        registry.parse_spec("adahorizon_nrom:source=cont")
    assert registry.parse_spec("adahorizon_norm:source=cont:gripper_threshold=none:threshold=0.1") == {
        "name": "adahorizon_norm", "source": "cont", "gripper_threshold": None, "threshold": 0.1}
    with pytest.raises(ValueError, match="q01 / q99"):
        registry.build("adahorizon_norm", {})
    with pytest.raises(ValueError, match="source"):
        registry.build("adahorizon_norm", {"source": "both"}, q01=Q01, q99=Q99)
    with pytest.raises(ValueError, match="q99 > q01"):
        registry.build("cogact_norm", {}, q01=Q01, q99=Q01)
    assert registry.label("adahorizon_norm", {"q01": (1.0,), "source": "cont", "threshold": 0.123456}) == \
        "AdaHorizon, normalized MAD (source=cont, threshold=0.1235)"


@pytest.mark.parametrize("name", ["adahorizon_norm", "act_decay", "cogact_norm", "adahorizon"])
def test_full_config_round_trips_through_json(name, tmp_path):
    e, cfg = registry.build(name, {"source": "cont"} if name != "adahorizon" else {"threshold": 0.01},
                            q01=Q01, q99=Q99)
    if name == "adahorizon_norm":
        cfg = calibrate.calibrated_config(cfg, (0.123456, 0.4))
        e = registry.ensembler_from_config(cfg)
        assert dict(e.config)["threshold"] == 0.1235
    path = str(tmp_path / "ens.json")
    calibrate.save_ensembler_config(path, cfg, {"seeds": "validation"})
    back = registry.ensembler_from_config(calibrate.load_ensembler_config(path))
    assert back.name == e.name and back.config == e.config
    hash(back.config)  # a compiled program is cached on it
    cont, disc = _episode(np.random.default_rng(7), 1)[0]
    a = jax.jit(e.step)(e.init(B), _pred(cont, disc), ALL)[1]
    b = jax.jit(back.step)(back.init(B), _pred(cont, disc), ALL)[1]
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert json.loads(json.dumps(cfg, default=list))["name"] == name
    with pytest.raises(ValueError, match="no calibration episode"):
        calibrate.calibrated_config(cfg, None)
