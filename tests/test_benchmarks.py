"""The statistics the benchmark reports rest on (benchmarks/compare.py), against hand-computed values."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))

from compare import iqm, probability_of_improvement, stratified_bootstrap  # noqa: E402


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm(np.arange(8.0)) == 3.5  # 2, 3, 4, 5
    assert iqm(np.array([1.0, 2.0, 3.0, 4.0, 100.0])) == 3.0  # one run cut at each end: an outlier does not move it
    assert np.isnan(iqm(np.array([])))


def test_probability_of_improvement_counts_ties_half():
    assert probability_of_improvement(np.array([1.0, 2.0]), np.array([1.0, 0.0])) == 0.875  # (0.5 + 1 + 1 + 1) / 4
    assert probability_of_improvement(np.array([3.0]), np.array([3.0])) == 0.5
    assert probability_of_improvement(np.zeros(3), np.ones(5)) == 0.0


def test_stratified_bootstrap_resamples_within_each_group():
    rng = np.random.default_rng(0)
    samples = {"a": np.array([0.0, 0.0, 0.0]), "b": np.array([1.0, 2.0, 3.0])}
    low, high = stratified_bootstrap(samples, lambda d: d["b"].mean() - d["a"].mean(), rng, n=500)
    assert 1.0 <= low < 2.0 < high <= 3.0  # only b varies, within its own values
    constant = stratified_bootstrap({"a": np.full(4, 5.0)}, lambda d: d["a"].mean(), rng, n=50)
    assert constant == pytest.approx((5.0, 5.0))
