import math

import numpy as np
import pytest

from sb3_sequel.segments import Segments
from sb3_sequel.teachers import PRESETS, ScriptedTeacher


def _segs(returns_per_step: np.ndarray, length: int = 10) -> Segments:
    n = len(returns_per_step)
    rewards = np.repeat(returns_per_step[:, None], length, axis=1).astype(np.float32)
    return Segments(
        np.zeros((n, length, 1), np.float32), np.zeros((n, length, 1), np.float32), rewards, np.ones((n, length), bool)
    )


def test_oracle_always_prefers_the_higher_return():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=1000), rng.normal(size=1000)
    labels = ScriptedTeacher("oracle").label(_segs(a), _segs(b))
    np.testing.assert_array_equal(labels, (b > a).astype(float))


def test_mistake_flips_about_ten_percent():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=20000), rng.normal(size=20000)
    labels = ScriptedTeacher("mistake", seed=3).label(_segs(a), _segs(b))
    flipped = np.mean(labels != (b > a))
    assert 0.09 < flipped < 0.11


def test_noisy_teacher_follows_the_bradley_terry_probability():
    n = 20000
    a = np.zeros(n)
    b = np.full(n, 0.1)  # per step: return difference of 1.0 over 10 steps
    labels = ScriptedTeacher("noisy", seed=0).label(_segs(a), _segs(b))
    expected = 1 / (1 + math.exp(-1.0))
    assert abs(labels.mean() - expected) < 0.015


def test_myopic_weighting_matches_hand_computation():
    t = ScriptedTeacher("myopic")
    rewards = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    seg = Segments(np.zeros((2, 3, 1), np.float32), np.zeros((2, 3, 1), np.float32), rewards, np.ones((2, 3), bool))
    np.testing.assert_allclose(t.weighted_returns(seg), [0.9**2, 1.0])
    # the early reward counts less: the segment with the late reward wins although raw returns are equal
    labels = t.label(seg[np.array([0])], seg[np.array([1])])
    assert labels[0] == 1.0


def test_skip_and_equal_use_the_margin_once():
    t = ScriptedTeacher("skip")
    t.set_margin(10.0)  # skip threshold 1.0 on returns
    labels = t.label(_segs(np.array([0.05, 0.5])), _segs(np.array([0.08, 0.0])))  # returns 0.5/0.8 and 5/0
    assert math.isnan(labels[0]) and labels[1] == 0.0
    # a negative mean return (SocialNav) gives a negative threshold, as in B-Pref: skip only when both are worse
    t.set_margin(-20.0)  # skip threshold -2.0
    labels = t.label(_segs(np.array([-0.5, -0.1])), _segs(np.array([-0.3, -0.3])))  # returns -5/-3 and -1/-3
    assert math.isnan(labels[0]) and labels[1] == 0.0
    e = ScriptedTeacher("equal")
    e.set_margin(-10.0)  # equal threshold 1.0: a width, so the sign does not matter
    labels = e.label(_segs(np.array([0.0, 0.0])), _segs(np.array([0.05, 0.5])))  # differences 0.5 and 5
    np.testing.assert_array_equal(labels, [0.5, 1.0])


def test_the_equal_test_uses_the_plain_returns_as_b_pref_before_the_myopic_weighting():
    def segs(rows):
        rewards = np.asarray(rows, np.float32)
        n, h = rewards.shape
        return Segments(np.zeros((n, h, 1), np.float32), np.zeros((n, h, 1), np.float32), rewards, np.ones((n, h), bool))

    teacher = ScriptedTeacher(gamma=0.5, eps_equal=0.1)
    teacher.set_margin(1.0)
    # equal plain returns (1 and 1), unequal weighted ones (0.125 and 1): equal
    # plain returns 0.85 apart, weighted ones 0.0625 apart (1 against 0.9 x 0.125 + 0.95): σ1 preferred
    labels = teacher.label(segs([[1, 0, 0, 0], [0, 0, 0, 1]]), segs([[0, 0, 0, 1], [0.9, 0, 0, 0.95]]))
    np.testing.assert_array_equal(labels, [0.5, 1.0])  # before: [1.0, 0.5]


def test_presets_and_validation():
    assert set(PRESETS) == {"oracle", "mistake", "noisy", "skip", "myopic", "equal"}
    assert ScriptedTeacher("noisy").beta == 1.0 and ScriptedTeacher("myopic").gamma == 0.9
    assert ScriptedTeacher(beta=-1).beta == math.inf
    with pytest.raises(ValueError, match="preset"):
        ScriptedTeacher("lazy")
    with pytest.raises(ValueError, match="eps_mistake"):
        ScriptedTeacher(eps_mistake=1.5)
    with pytest.raises(ValueError, match="gamma"):
        ScriptedTeacher(gamma=0.0)
    for beta in (-2, 0, float("nan"), "1"):  # before: "beta must be in (0.0, inf)", which excluded inf and hid -1
        with pytest.raises(ValueError, match=r"^beta must be > 0, or math.inf / -1 for a perfectly rational teacher"):
            ScriptedTeacher(beta=beta)
