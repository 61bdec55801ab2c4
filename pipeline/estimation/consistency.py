"""Consistency tests of a filter's innovations: NIS chi-square test, Ljung-Box whiteness.

The normalised innovation squared ``NIS_k = nu_k^T S_k^{-1} nu_k`` of a filterpy run is
checked with :func:`nis_consistency`: ``n * mean(NIS)`` is chi-square with ``n dof``
degrees of freedom for a consistent filter; :func:`whiteness` adds a Ljung-Box test of
the normalised innovations (a model that misses a harmonic leaves them coloured).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import stats


def nis_consistency(nis: np.ndarray, dof: int, *, alpha: float = 0.05) -> dict[str, Any]:
    """Chi-square consistency test of the normalised innovation squared.

    For a consistent filter the NIS values are independent chi-square(``dof``) so that
    ``n * mean(NIS) ~ chi2(n * dof)``; the two-sided ``1 - alpha`` acceptance region of
    the mean is ``[chi2.ppf(alpha/2, n dof) / n, chi2.ppf(1 - alpha/2, n dof) / n]``.
    Also reported: the fraction of single NIS values outside their own two-sided
    ``1 - alpha`` region (``~alpha`` when consistent).

    Parameters
    ----------
    nis : ndarray
        NIS values (NaN entries are ignored).
    dof : int
        measurement dimension.
    alpha : float
        test level.

    Returns
    -------
    dict
        ``mean, n, dof, bounds, consistent, fraction_outside, alpha``.
    """
    v = np.asarray(nis, dtype=float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"mean": None, "n": 0, "dof": dof, "bounds": [None, None], "consistent": False,
                "fraction_outside": None, "alpha": alpha}
    lo = stats.chi2.ppf(alpha / 2, n * dof) / n
    hi = stats.chi2.ppf(1 - alpha / 2, n * dof) / n
    one_lo, one_hi = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], dof)
    mean = float(v.mean())
    return {
        "mean": mean,
        "n": n,
        "dof": dof,
        "bounds": [float(lo), float(hi)],
        "consistent": bool(lo <= mean <= hi),
        "fraction_outside": float(np.mean((v < one_lo) | (v > one_hi))),
        "alpha": alpha,
    }


def whiteness(nu: np.ndarray, *, max_lag: int = 5) -> dict[str, Any]:
    """Autocorrelation of normalised innovations (Ljung-Box test).

    Parameters
    ----------
    nu : ndarray, shape (N,)
        normalised scalar innovations ``nu / sqrt(S)`` (NaN = missing, dropped).
    max_lag : int
        largest lag.

    Returns
    -------
    dict
        ``acf`` (lags 1..max_lag), Ljung-Box ``q`` and ``p_value``.
    """
    x = np.asarray(nu, dtype=float)
    x = x[np.isfinite(x)]
    n = x.size
    if n <= max_lag + 2:
        return {"acf": [], "q": None, "p_value": None}
    x = x - x.mean()
    c0 = float(x @ x)
    acf = np.array([float(x[k:] @ x[:-k]) / c0 for k in range(1, max_lag + 1)])
    q = n * (n + 2) * float(np.sum(acf**2 / (n - np.arange(1, max_lag + 1))))
    return {"acf": acf.tolist(), "q": q, "p_value": float(stats.chi2.sf(q, max_lag))}
