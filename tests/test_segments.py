import numpy as np
import pytest

from sb3_sequel.segments import SegmentBuffer, SegmentRecorder, Segments


def _run(recorder, n_envs, steps, term_at=None, trunc_at=None):
    """Feed `steps` steps; obs value = global step counter so segments can be traced back."""
    for t in range(steps):
        obs = np.full((n_envs, 2), t, dtype=np.float32)
        act = np.full((n_envs, 1), -t, dtype=np.float32)
        rew = np.ones(n_envs, dtype=np.float32)
        term = np.zeros(n_envs, dtype=bool)
        trunc = np.zeros(n_envs, dtype=bool)
        if term_at is not None and t in term_at:
            term[term_at[t]] = True
        if trunc_at is not None and t in trunc_at:
            trunc[trunc_at[t]] = True
        recorder.add(obs, act, rew, term, trunc)


def test_full_windows_are_consecutive_steps_of_one_episode():
    buf = SegmentBuffer(100, 5, 2, 1)
    rec = SegmentRecorder(2, buf)
    _run(rec, 2, 12)
    assert len(buf) == 4  # two full windows per env
    segs = buf.all()
    assert segs.mask.all()
    starts = sorted(segs.obs[:, 0, 0].tolist())
    assert starts == [0, 0, 5, 5]
    np.testing.assert_array_equal(np.diff(segs.obs[:, :, 0], axis=1), 1)


def test_terminated_episode_is_padded_with_absorbing_steps():
    buf = SegmentBuffer(100, 5, 2, 1)
    rec = SegmentRecorder(1, buf)
    _run(rec, 1, 3, term_at={2: [0]})  # episode of 3 steps falls
    assert len(buf) == 1
    seg = buf.all()
    np.testing.assert_array_equal(seg.mask[0], [True, True, True, False, False])
    np.testing.assert_array_equal(seg.rewards[0], [1, 1, 1, 0, 0])
    assert (seg.obs[0, 3:] == 0).all()


def test_truncated_partial_window_is_dropped_and_never_mixes_episodes():
    buf = SegmentBuffer(100, 5, 2, 1)
    rec = SegmentRecorder(1, buf)
    _run(rec, 1, 13, trunc_at={7: [0]})  # episode 1: steps 0-7 (truncated), episode 2 starts at step 8
    segs = buf.all()
    # window [0..4] of episode 1, partial [5..7] dropped, window [8..12] of episode 2
    assert sorted(segs.obs[:, 0, 0].tolist()) == [0, 8]
    assert segs.mask.all()


def test_buffer_is_a_bounded_fifo():
    buf = SegmentBuffer(3, 2, 1, 1)
    for k in range(5):
        buf.add(
            Segments(
                np.full((1, 2, 1), k, np.float32),
                np.zeros((1, 2, 1), np.float32),
                np.zeros((1, 2), np.float32),
                np.ones((1, 2), bool),
            )
        )
    assert len(buf) == 3
    assert sorted(buf.all().obs[:, 0, 0].tolist()) == [2, 3, 4]
    assert sorted(buf.get(buf.indices(most_recent=2)).obs[:, 0, 0].tolist()) == [3, 4]
    assert sorted(buf.get(buf.indices(newer_than=3)).obs[:, 0, 0].tolist()) == [4]


def test_bad_buffer_arguments():
    with pytest.raises(ValueError, match="capacity"):
        SegmentBuffer(1, 5, 2, 1)
    with pytest.raises(ValueError, match="length"):
        SegmentBuffer(10, 0, 2, 1)
