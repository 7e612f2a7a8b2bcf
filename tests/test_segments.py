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


def test_a_buffer_refuses_segments_of_other_sizes_and_never_mixes_render_states():
    def segs(k, obs_dim=2, states=None):
        return Segments(np.full((1, 3, obs_dim), k, np.float32), np.zeros((1, 3, 1), np.float32),
                        np.zeros((1, 3), np.float32), np.ones((1, 3), bool), states)  # fmt: skip

    buf = SegmentBuffer(capacity=2, length=3, obs_dim=2, act_dim=1)
    with pytest.raises(ValueError, match=r"segments have obs of shape \(3, 1\) .* the buffer stores \(3, 2\)"):
        buf.add(segs(0, obs_dim=1))  # before: broadcast into both columns
    assert buf.total_added == 0
    buf.add(segs(1, states=np.full((1, 3, 4), 7.0)))
    buf.add(segs(2))
    buf.add(segs(3))  # over the slot of the segment with states
    newest = buf.get(buf.indices(most_recent=1))
    assert newest.obs[0, 0, 0] == 3 and (newest.states == 0).all()  # before: segment 1's states
    assert len(buf.indices(most_recent=0)) == 0  # before: every slot


def test_render_states_of_another_size_are_padded_with_nan_not_refused():
    """A run resumed from a checkpoint whose render states lack the episode's layout (27 values on a Meta-World task
    where they now have 30): both kinds stay in the pool, the narrower padded with NaN (the renderer skips it)."""
    buf = SegmentBuffer(capacity=3, length=2, obs_dim=1, act_dim=1)

    def segs(states):
        return Segments(np.zeros((1, 2, 1), np.float32), np.zeros((1, 2, 1), np.float32), np.zeros((1, 2), np.float32),
                        np.ones((1, 2), bool), states)  # fmt: skip

    buf.add(segs(np.full((1, 2, 3), 1.0)))
    buf.add(segs(np.full((1, 2, 5), 2.0)))  # before: "could not broadcast" mid-run
    buf.add(segs(np.full((1, 2, 3), 3.0)))
    states = buf.get(np.arange(3)).states
    assert states.shape == (3, 2, 5)
    np.testing.assert_array_equal(states[:, 0, :3], [[1.0] * 3, [2.0] * 3, [3.0] * 3])
    assert np.isnan(states[[0, 2], :, 3:]).all() and (states[1, :, 3:] == 2.0).all()


def test_bad_buffer_arguments():
    with pytest.raises(ValueError, match="capacity"):
        SegmentBuffer(1, 5, 2, 1)
    with pytest.raises(ValueError, match="length"):
        SegmentBuffer(10, 0, 2, 1)


def test_concatenate_keeps_every_array_and_states_only_when_all_parts_have_them():
    rng = np.random.default_rng(0)

    def part(n, states):
        return Segments(rng.normal(size=(n, 4, 2)).astype(np.float32), rng.normal(size=(n, 4, 1)).astype(np.float32),
                        rng.normal(size=(n, 4)).astype(np.float32), rng.random((n, 4)) > 0.3,
                        rng.normal(size=(n, 4, 5)) if states else None)  # fmt: skip

    a, b = part(2, True), part(3, True)
    joined = Segments.concatenate([a, b])
    for name in ("obs", "actions", "rewards", "mask", "states"):
        np.testing.assert_array_equal(getattr(joined, name), np.concatenate([getattr(a, name), getattr(b, name)]))
    assert Segments.concatenate([a, part(1, False)]).states is None


def test_a_buffer_state_round_trips_with_render_states_and_wrong_states_are_named():
    rng = np.random.default_rng(1)
    buf = SegmentBuffer(capacity=4, length=3, obs_dim=2, act_dim=1)
    segs = Segments(rng.normal(size=(3, 3, 2)).astype(np.float32), rng.normal(size=(3, 3, 1)).astype(np.float32),
                    rng.normal(size=(3, 3)).astype(np.float32), np.ones((3, 3), bool), rng.normal(size=(3, 3, 6)))  # fmt: skip
    buf.add(segs)
    state = buf.state()
    other = SegmentBuffer(capacity=10, length=3, obs_dim=2, act_dim=1)
    other.load_state(state)
    assert other.capacity == 4 and len(other) == 3 and other.total_added == 3
    np.testing.assert_array_equal(other.states, buf.states)
    np.testing.assert_array_equal(other.all().obs, buf.all().obs)
    np.testing.assert_array_equal(other.indices(most_recent=2), buf.indices(most_recent=2))
    with pytest.raises(ValueError, match=r"^the state holds segments of shape \(3, 2\) with \(3, 1\) actions, this "
                                         r"buffer stores \(3, 5\) with \(3, 1\)$"):  # fmt: skip
        SegmentBuffer(capacity=4, length=3, obs_dim=5, act_dim=1).load_state(state)
    with pytest.raises(ValueError, match=r"^the state's rewards has 2 rows, its obs 4$"):
        other.load_state({**state, "rewards": state["rewards"][:2]})
    with pytest.raises(ValueError, match=r"^the state's mask has shape \(4, 7\), expected \(4, 3\)$"):
        other.load_state({**state, "mask": np.ones((4, 7), bool)})
    small = {k: (v[:2] if isinstance(v, np.ndarray) else v) for k, v in state.items()}
    other.load_state(small)  # two segments are enough
    assert other.capacity == 2
    with pytest.raises(ValueError, match=r"^capacity must be at least 2 segments, got 1$"):
        other.load_state({k: (v[:1] if isinstance(v, np.ndarray) else v) for k, v in state.items()})
