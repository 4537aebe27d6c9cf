"""The resumable shuffle on its own (no TensorFlow): epochs are permutations, any position resumes."""

import numpy as np
import pytest

from evla_jax.data.sampler import DatasetStream, Exhausted, Mixture, host_episodes
from evla_jax.data.trajectory import Episode

LENGTHS = [3, 7, 1, 5, 9, 4, 6]


def _loader(k):
    def load(i):
        t = LENGTHS[i] + k  # dataset k's episodes are k steps longer
        z = np.zeros((t, 1))
        return Episode(actions=z, chunks=z[:, None], pad_mask=z[:, None] > 0, proprio=z,
                       instructions=[b""] * t, images=[b""] * t, wrist_images=None, episode_id=i)
    return load


def _stream(k=0, state=None, buffer=8, **kw):
    return DatasetStream(_loader(k), np.arange(len(LENGTHS)), seed=4, dataset_index=k,
                         shuffle_buffer=buffer, state=state, **kw)


def _frames(s, n):
    return [(ep.episode_id, t) for ep, t in (s.next() for _ in range(n))]


def test_each_epoch_is_a_permutation_of_all_frames():
    total = sum(LENGTHS)
    s = _stream()
    everything = sorted((e, t) for e, n in enumerate(LENGTHS) for t in range(n))
    epochs = [_frames(s, total) for _ in range(3)]
    for ep in epochs:
        assert sorted(ep) == everything
    assert epochs[0] != epochs[1]
    unshuffled = _stream(shuffle=False)
    assert _frames(unshuffled, total) == [(e, t) for e, n in enumerate(LENGTHS) for t in range(n)]


def test_resume_from_any_position():
    ref = _stream(buffer=6)
    stream = _frames(ref, 120)
    for cut in (0, 1, 5, 17, 35, 36, 80):
        s = _stream(buffer=6)
        _frames(s, cut)
        resumed = _stream(state=s.state(), buffer=6)
        assert _frames(resumed, 120 - cut) == stream[cut:], cut


def test_mixture_resume_and_weights():
    def mix(state=None):
        streams = [_stream(k, state["streams"][k] if state else None) for k in range(2)]
        return Mixture(streams, [1.0, 4.0], seed=9, frames=state["frames"] if state else 0)

    m = mix()
    picks = [m.next() for _ in range(3000)]
    ks = np.array([k for k, _, _ in picks])
    assert abs(ks.mean() - 0.8) < 0.03
    m2 = mix()
    for _ in range(1500):
        m2.next()
    m3 = mix(m2.state())
    rest = [(k, ep.episode_id, t) for k, ep, t in (m3.next() for _ in range(1500))]
    assert rest == [(k, ep.episode_id, t) for k, ep, t in picks[1500:]]
    with pytest.raises(ValueError, match="weights"):
        Mixture([_stream()], [0.0], seed=0)


def test_num_epochs_and_hosts():
    s = _stream(num_epochs=1)
    _frames(s, sum(LENGTHS))
    with pytest.raises(Exhausted):
        s.next()
    np.testing.assert_array_equal(host_episodes(7, 1, 3), [1, 4])
    with pytest.raises(ValueError, match="fewer than host_count"):
        host_episodes(2, 0, 3, "tiny")


def test_head_repeat_emits_each_episodes_first_frames_that_many_times_an_epoch():
    from collections import Counter

    head, r = 2, 3
    per_epoch = sum(LENGTHS) + sum(min(head, n) for n in LENGTHS) * (r - 1)
    s = _stream(head_repeat=r, head_frames=head)
    first = Counter(_frames(s, per_epoch))
    want = Counter({(e, t): (r if t < head else 1) for e, n in enumerate(LENGTHS) for t in range(n)})
    assert first == want  # episode 2 has one step: it is repeated, nothing past its end
    assert Counter(_frames(s, per_epoch)) == want  # the next epoch too
    # resumes like any stream: the same frames from a saved position
    ref = _frames(_stream(head_repeat=r, head_frames=head), 40)
    s2 = _stream(head_repeat=r, head_frames=head)
    _frames(s2, 13)
    again = _stream(state=s2.state(), head_repeat=r, head_frames=head)
    assert _frames(again, 27) == ref[13:]
    for bad in ({"head_repeat": 0}, {"head_frames": 0}, {"head_repeat": 1.5}):
        with pytest.raises(ValueError, match="head_"):
            _stream(**bad)
