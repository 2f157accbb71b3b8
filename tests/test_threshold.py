"""Tests of pipeline/threshold.py: GHT and its special cases (Otsu, MET, percentile)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.threshold import ght, histogram, minimum_error, otsu


def _bimodal(rng: np.random.Generator):
    """A random bimodal histogram of integer counts (sometimes normalised), bins on a random
    affine axis (negative values and spans from 0.5 to 20 included)."""
    bins = int(rng.integers(16, 257))
    m1, m2 = rng.uniform(0.1, 0.4), rng.uniform(0.6, 0.9)
    s1, s2 = rng.uniform(0.02, 0.1, 2)
    v = np.concatenate([rng.normal(m1, s1, int(rng.integers(100, 5000))),
                        rng.normal(m2, s2, int(rng.integers(100, 5000)))])
    counts, edges = np.histogram(v, bins=bins, range=(min(v.min(), 0.0), max(v.max(), 1.0)))
    x = rng.uniform(-5, 5) + rng.uniform(0.5, 20) * 0.5 * (edges[1:] + edges[:-1])
    n = counts.astype(np.float64)
    if rng.random() < 0.5:
        n = n / n.sum()
    return n, x


def test_ght_with_pinned_variances_is_otsu_on_many_histograms():
    rng = np.random.default_rng(1)
    for i in range(200):
        n, x = _bimodal(rng)
        t_ght, _ = ght(n, x, nu=np.inf, tau=1e-6)
        assert t_ght == pytest.approx(otsu(n, x), abs=1e-9), f"histogram {i}"


def test_otsu_ignores_splits_with_an_empty_class():
    # trailing empty bins: the split leaving the upper class empty has no between-class variance
    # (float round-off in the upper-class sums made it look like a huge between-class variance)
    n = 3333.0 * np.array([5, 9, 5, 0, 0, 0, 4, 8, 4, 0, 0, 0], dtype=float)
    x = np.linspace(0.1, 1.2, 12) * 3.7
    t = otsu(n, x)
    assert x[2] <= t <= x[5]
    assert t == pytest.approx(ght(n, x, np.inf, 1e-6)[0], abs=1e-12)


def test_ght_nu0_is_minimum_error_on_many_histograms():
    rng = np.random.default_rng(2)
    for i in range(200):
        n, x = _bimodal(rng)
        t_ght, score = ght(n, x, 0.0, 0.0, 0.0, 0.5)
        assert t_ght == pytest.approx(minimum_error(n, x), abs=1e-9), f"histogram {i}"
        assert score.shape == (len(n) - 1,)


@pytest.mark.parametrize("params", [dict(), dict(nu=np.inf, tau=1e-6), dict(nu=200.0, tau=0.05)])
def test_ght_finds_the_valley_of_a_clear_bimodal_histogram(params):
    x = np.linspace(0.0, 1.0, 101)
    n = 1000 * np.exp(-(x - 0.25) ** 2 / (2 * 0.05 ** 2)) + 600 * np.exp(-(x - 0.75) ** 2 / (2 * 0.05 ** 2))
    t, _ = ght(n, x, **params)
    valley = x[25 + np.argmin(n[25:76])]
    assert 0.25 < t < 0.75
    assert abs(t - valley) < 0.08


def test_otsu_and_met_find_the_valley():
    x = np.linspace(0.0, 1.0, 101)
    n = 1000 * np.exp(-(x - 0.2) ** 2 / (2 * 0.04 ** 2)) + 1000 * np.exp(-(x - 0.8) ** 2 / (2 * 0.04 ** 2))
    assert otsu(n, x) == pytest.approx(0.5, abs=0.02)
    assert minimum_error(n, x) == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize("omega", [0.1, 0.3, 0.5, 0.8])
def test_large_kappa_gives_the_omega_percentile(omega):
    rng = np.random.default_rng(3)
    x = np.linspace(0.0, 2.0, 200)
    n = rng.integers(1, 50, size=200).astype(float)
    t, _ = ght(n, x, 0.0, 0.0, kappa=1e9, omega=omega)
    cdf = np.cumsum(n) / n.sum()
    k = int(np.argmin(np.abs(cdf[:-1] - omega)))
    assert t == pytest.approx(x[k], abs=1e-12)
    # the lower class holds about omega of the mass
    assert n[x <= t].sum() / n.sum() == pytest.approx(omega, abs=0.02)


@pytest.mark.parametrize("n, x", [
    (np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0])),            # length mismatch
    (np.array([1.0]), np.array([0.0])),                            # fewer than 2 bins
    (np.array([1.0, -1.0, 3.0]), np.array([0.0, 1.0, 2.0])),       # negative count
    (np.array([1.0, 2.0, 3.0]), np.array([0.0, 2.0, 1.0])),        # descending bins
    (np.ones((2, 3)), np.ones((2, 3))),                            # not 1-D
])
def test_bad_inputs_raise_value_error(n, x):
    for f in (lambda: ght(n, x), lambda: otsu(n, x), lambda: minimum_error(n, x)):
        with pytest.raises(ValueError):
            f()


def test_histogram_clips_into_range():
    counts, centres = histogram(np.array([-1.0, 0.05, 0.15, 0.15, 5.0]), bins=4, upper=0.4)
    assert centres == pytest.approx([0.05, 0.15, 0.25, 0.35])
    assert counts.tolist() == [2.0, 2.0, 0.0, 1.0]
