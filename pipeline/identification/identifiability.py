"""Identifiability report of a grey-box fit: what the data does and does not pin down.

All uncertainty figures are *local*: from the weighted residual Jacobian J at the
solution, cov = s^2 (J^T J)^-1 with s^2 = 2 cost / (N - p) (nlgreyest's covariance).
Because the residuals of a time series are correlated, a second set of std devs is
inflated by sqrt(N / N_eff), N_eff = N (1 - rho1) / (1 + rho1) from the lag-1
autocorrelation rho1 of the residuals.

* coefficients at a bound are reported as such, without a std;
* dead coefficients: no residual reacts (Jacobian column ~ 0);
* flat directions: small singular values of the column-scaled Jacobian, printed as
  the combination of coefficients the data cannot fix, and the combinations it does;
* pairs with |corr| > 0.95;
* "identifiable": interior, live coefficients whose corrected std is <= 5 % of the
  value, i.e. the data pin them to +-10 % at about 95 % confidence (two std devs) -- a
  correlated pair can still be pinned when the data are rich enough
  (docs/decisions/identification-identifiable-threshold.md), and, on three or more
  trials, whose leave-one-trial-out std is <= 10 % of the value: the trials agree on it
  (a model-form difference makes them disagree, docs/decisions/identification-jackknife.md).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: relative singular value below which a direction counts as flat
FLAT_RATIO = 1e-3
#: relative column norm below which a coefficient counts as dead
DEAD_RATIO = 1e-8
#: relative distance to a bound (of the bound range) that counts as "at the bound"
AT_BOUND = 1e-4
CORR_LIMIT = 0.95
#: a coefficient is called identifiable when its autocorrelation-corrected local std is
#: at most this fraction of its value (and it is interior and live): two std devs
#: within 10 %
IDENTIFIABLE_REL_STD = 0.05
#: ... and, fitted on at least :data:`JACKKNIFE_MIN_TRIALS` trials, when its
#: leave-one-trial-out (jackknife) std is at most this fraction of its value: a
#: coefficient the trials disagree on is not pinned by "the data" but by which trials
#: were chosen (docs/decisions/identification-jackknife.md)
JACKKNIFE_REL_STD = 0.10
JACKKNIFE_MIN_TRIALS = 3


def _combination(vec: np.ndarray, names: list[str]) -> str:
    order = np.argsort(-np.abs(vec))
    terms = [f"{vec[i]:+.2f} {names[i]}" for i in order if abs(vec[i]) >= 0.1]
    return " ".join(terms) if terms else "0"


def residual_harmonics(t: np.ndarray, r: np.ndarray, f: float) -> dict[str, float]:
    """Amplitude of a residual signal at 0, f, 2f, 3f (least-squares harmonic fit)."""
    cols = [np.ones_like(t)]
    for k in (1, 2, 3):
        cols += [np.cos(2 * np.pi * k * f * t), np.sin(2 * np.pi * k * f * t)]
    A = np.stack(cols, axis=1)
    m = np.isfinite(r)
    c, *_ = np.linalg.lstsq(A[m], r[m], rcond=None)
    return {"0": float(abs(c[0])), "f": float(math.hypot(c[1], c[2])),
            "2f": float(math.hypot(c[3], c[4])), "3f": float(math.hypot(c[5], c[6]))}


def autocorrelation(r: np.ndarray, max_lag: int) -> np.ndarray:
    r = r[np.isfinite(r)]
    r = r - r.mean()
    den = float(r @ r)
    if den == 0:
        return np.zeros(max_lag + 1)
    return np.array([float(r[: r.size - k] @ r[k:]) / den for k in range(max_lag + 1)])


def jackknife_std(J: np.ndarray, r: np.ndarray, sizes: list[int], columns: list[int]
                  ) -> np.ndarray | None:
    """Leave-one-trial-out std of the coefficients in ``columns``, linearised.

    Leaving trial k out moves the solution by one Gauss-Newton step on the other trials'
    rows, dx_k = -pinv(J_-k) r_-k (no new simulation); the jackknife std is
    sqrt((K - 1)/K sum_k (dx_k - mean dx)^2).  Rows after the trials' blocks (a prior)
    stay in every fit.  None with fewer than :data:`JACKKNIFE_MIN_TRIALS` trials.
    """
    if len(sizes) < JACKKNIFE_MIN_TRIALS or not columns:
        return None
    offs = np.concatenate([[0], np.cumsum(sizes)])
    steps = []
    for k in range(len(sizes)):
        keep = np.ones(r.size, bool)
        keep[offs[k]:offs[k + 1]] = False
        dx, *_ = np.linalg.lstsq(J[keep][:, columns], -r[keep], rcond=1e-12)
        steps.append(dx)
    steps = np.array(steps)
    K = len(sizes)
    return np.sqrt((K - 1) / K * np.sum((steps - steps.mean(axis=0)) ** 2, axis=0))


def identifiability_report(est, experiments) -> dict[str, Any]:
    """Build the report for a fitted :class:`GreyBoxIdentifier` ``est``."""
    names = list(est.names_)
    x = est.x_
    J = est.jacobian_
    r = est.residuals_
    n, p = J.shape
    # start-up rows left out of the residual (exact zeros) are not data
    n = min(n, getattr(est, "n_used_", n) + len(getattr(est, "_prior", ())))
    span = est._hi - est._lo
    at_lower = [names[i] for i in range(p) if x[i] - est._lo[i] <= AT_BOUND * span[i]]
    at_upper = [names[i] for i in range(p) if est._hi[i] - x[i] <= AT_BOUND * span[i]]
    col = np.linalg.norm(J, axis=0)
    dead = [names[i] for i in range(p) if col[i] <= DEAD_RATIO * max(col.max(), 1e-300)]
    # scale columns by the parameter magnitude: sensitivities to relative changes
    scale = np.maximum(np.abs(x), 1e-3 * span)
    Js = J * scale
    sv = np.linalg.svd(Js, compute_uv=True, full_matrices=False)
    s, Vt = sv[1], sv[2]
    flat, pinned = [], []
    for k in range(s.size):
        ratio = float(s[k] / s[0]) if s[0] > 0 else 0.0
        entry = {"singular_value_ratio": ratio, "combination": _combination(Vt[k], names)}
        (flat if ratio < FLAT_RATIO else pinned).append(entry)
    # covariance of the interior, live coefficients
    interior = [i for i in range(p) if names[i] not in at_lower + at_upper + dead]
    dof = max(n - p, 1)
    s2 = 2.0 * est.cost_ / dof
    std = {nm: None for nm in names}
    std_c = {nm: None for nm in names}
    corr = {a: {b: None for b in names} for a in names}
    # effective sample size from the lag-1 autocorrelation of each experiment's residuals
    rho = autocorrelation(r, 1)[1] if r.size > 2 else 0.0
    rho = min(max(rho, 0.0), 0.999)
    inflation = math.sqrt((1 + rho) / (1 - rho))
    if interior:
        Ji = J[:, interior]
        JtJ = Ji.T @ Ji
        cov = s2 * np.linalg.pinv(JtJ, rcond=1e-12)
        d = np.sqrt(np.clip(np.diag(cov), 0, None))
        for a, i in enumerate(interior):
            std[names[i]] = float(d[a])
            std_c[names[i]] = float(d[a] * inflation)
            for b, j in enumerate(interior):
                denom = d[a] * d[b]
                corr[names[i]][names[j]] = float(cov[a, b] / denom) if denom > 0 else None
    pairs = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            c = corr[names[a]][names[b]]
            if c is not None and abs(c) > CORR_LIMIT:
                pairs.append({"pair": [names[a], names[b]], "corr": c})
    # per experiment and output: fit %, RMSE, harmonics of the residual, autocorrelation
    per_exp = {}
    off = 0
    for e in experiments:
        m = e.t.size
        entry = {}
        pred = est.predict(e)
        for o in est.outputs:
            from pipeline.identification.greybox import fit_percent, rmse

            res_o = e.outputs[o] - pred[o].to_numpy()
            lag_cycle = max(1, int(round(1.0 / (e.tail_beat_frequency * e.dt))))
            ac = autocorrelation(res_o, lag_cycle)
            entry[o] = {
                "fit_percent": fit_percent(e.outputs[o], pred[o].to_numpy()),
                "rmse": rmse(e.outputs[o], pred[o].to_numpy()),
                "residual_harmonics": residual_harmonics(e.t, res_o, e.tail_beat_frequency),
                "residual_autocorrelation": {"lag1": float(ac[1]) if ac.size > 1 else None,
                                             "lag_one_cycle": float(ac[-1])},
            }
            off += m
        per_exp[e.trial_id] = entry
    sizes = [e.t.size * len(est.outputs) for e in experiments]
    jk = jackknife_std(J, r, sizes, interior)
    std_jk = {nm: None for nm in names}
    if jk is not None:
        for a, i in enumerate(interior):
            std_jk[names[i]] = float(jk[a])
    identifiable = [nm for nm in names if std_c[nm] is not None
                    and std_c[nm] <= IDENTIFIABLE_REL_STD * abs(x[names.index(nm)])
                    and (std_jk[nm] is None
                         or std_jk[nm] <= JACKKNIFE_REL_STD * abs(x[names.index(nm)]))]
    warnings = []
    if s2 > 4.0:
        warnings.append(
            f"residual variance {s2:.3g} x the measurement variance: the model does not "
            "explain the data to within the measurement noise (a model gap or a poor fit)")
    return {
        "label": "local (Jacobian at the solution)",
        "warnings": warnings,
        "std": std,
        "std_corrected": std_c,
        "correlation": corr,
        "at_lower_bound": at_lower,
        "at_upper_bound": at_upper,
        "dead": dead,
        "flat_directions": flat,
        "pinned_directions": pinned,
        "high_correlation_pairs": pairs,
        "identifiable": identifiable,
        "std_jackknife": std_jk,
        "residual_variance": s2,
        "residual_lag1_autocorrelation": float(rho),
        "effective_sample_fraction": float((1 - rho) / (1 + rho)),
        "per_experiment": per_exp,
    }
