"""Histogram thresholding: Barron's GHT, with Otsu and minimum-error thresholding (MET).

Barron, "A Generalization of Otsu's Method and Minimum Error Thresholding", ECCV 2020.
GHT fits, for every split of a histogram into a lower and an upper class, a Gaussian to
each class with a scaled-inverse-chi-squared prior on its variance (``nu`` pseudo-counts
at variance ``tau**2``) and a beta prior on the class weights (``kappa``, ``omega``),
and returns the split of maximal (approximate) posterior. Special cases, each tested:

- ``nu = 0, kappa = 0``: minimum-error thresholding (Kittler & Illingworth 1986);
- ``nu -> inf, tau -> 0, kappa = 0``: Otsu (1979). With ``nu = inf`` every class variance
  is pinned to ``tau**2`` and the score is dominated by ``-(d0 + d1) / tau**2``, the
  within-class scatter that Otsu minimises. (nu = 0 is not Otsu:
  that setting is MET.)
- ``kappa -> inf``: the ``omega``-th weighted percentile.

All functions take counts ``n`` (B,) >= 0 and ascending bin values ``x`` (B,) and return
a threshold in the units of ``x``: values ``<= t`` are the lower class.
"""

from __future__ import annotations

import numpy as np

_TINY = 1e-30


def _split_moments(n: np.ndarray, x: np.ndarray):
    """Per split k (lower class = bins 0..k, k = 0..B-2): weights, scatters."""
    n = np.asarray(n, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if n.ndim != 1 or n.shape != x.shape or len(n) < 2:
        raise ValueError("n and x must be 1-D arrays of the same length >= 2")
    if (n < 0).any() or np.any(np.diff(x) < 0):
        raise ValueError("counts must be >= 0 and bin values ascending")
    c0 = np.cumsum(n)[:-1]
    s0 = np.cumsum(n * x)[:-1]
    q0 = np.cumsum(n * x * x)[:-1]
    # upper-class sums accumulated from the top (not total - lower): an empty upper class then
    # has exactly zero sums, where round-off made s1 / w1 huge and Otsu pick the empty split
    c1, s1, q1 = (np.cumsum(a[::-1])[::-1][1:] for a in (n, n * x, n * x * x))
    w0, w1 = np.maximum(c0, _TINY), np.maximum(c1, _TINY)
    d0 = np.maximum(q0 - s0 * s0 / w0, 0.0)  # sum of n (x - mu0)^2 over the lower class
    d1 = np.maximum(q1 - s1 * s1 / w1, 0.0)
    return w0, w1, d0, d1, s0 / w0, s1 / w1


def _argmax_threshold(x: np.ndarray, score: np.ndarray) -> float:
    best = np.flatnonzero(score == score.max())
    return float(np.mean(np.asarray(x, dtype=np.float64)[:-1][best]))  # ties: their mean


def ght(n: np.ndarray, x: np.ndarray, nu: float = 0.0, tau: float = 0.0, kappa: float = 0.0,
        omega: float = 0.5) -> tuple[float, np.ndarray]:
    """Generalized histogram threshold.

    Parameters
    ----------
    n : (B,) counts. x : (B,) ascending bin values.
    nu : prior pseudo-count of the variance prior (same units as ``n``); ``np.inf`` allowed.
    tau : prior standard deviation (units of ``x``).
    kappa, omega : beta-prior strength and mode on the lower class's weight.

    Returns
    -------
    threshold : float, in the units of ``x``.
    score : (B-1,) the log-posterior of each split.
    """
    w0, w1, d0, d1, _, _ = _split_moments(n, x)
    total = w0 + w1
    p0, p1 = w0 / total, w1 / total
    if np.isinf(nu):
        v0 = v1 = np.full_like(w0, max(tau * tau, _TINY))
    else:
        v0 = np.maximum((p0 * nu * tau * tau + d0) / (p0 * nu + w0), _TINY)
        v1 = np.maximum((p1 * nu * tau * tau + d1) / (p1 * nu + w1), _TINY)
    f0 = -d0 / v0 - w0 * np.log(v0) + 2.0 * (w0 + kappa * omega) * np.log(w0)
    f1 = -d1 / v1 - w1 * np.log(v1) + 2.0 * (w1 + kappa * (1.0 - omega)) * np.log(w1)
    score = f0 + f1
    return _argmax_threshold(x, score), score


def otsu(n: np.ndarray, x: np.ndarray) -> float:
    """Otsu's threshold: the split of maximal between-class variance w0 w1 (mu0 - mu1)^2."""
    w0, w1, _, _, mu0, mu1 = _split_moments(n, x)
    return _argmax_threshold(x, w0 * w1 * (mu0 - mu1) ** 2)


def minimum_error(n: np.ndarray, x: np.ndarray) -> float:
    """Kittler-Illingworth minimum-error threshold (two Gaussians of free variance)."""
    w0, w1, d0, d1, _, _ = _split_moments(n, x)
    v0, v1 = np.maximum(d0 / w0, _TINY), np.maximum(d1 / w1, _TINY)
    score = 2 * (w0 * np.log(w0) + w1 * np.log(w1)) - w0 * np.log(v0) - w1 * np.log(v1)
    return _argmax_threshold(x, score)


def histogram(values: np.ndarray, bins: int, upper: float) -> tuple[np.ndarray, np.ndarray]:
    """Counts (bins,) and bin centres (bins,) of ``values`` clipped to [0, upper]."""
    edges = np.linspace(0.0, upper, bins + 1)
    counts, _ = np.histogram(np.clip(values, 0.0, upper), bins=edges)
    return counts.astype(np.float64), 0.5 * (edges[:-1] + edges[1:])
