"""Maximum-likelihood noise fitting shared by the position and tail-beat filters.

Both filters fit their measurement and process noise the same way
(:func:`maximise_likelihood`): the parameters are searched in log space with
:func:`scipy.optimize.minimize` (L-BFGS-B, finite-difference gradient) on the innovation
negative log-likelihood of a compiled replica of the filter
(:mod:`pipeline.estimation._kernels`).  Outliers are found with the likelihood's dynamic
gate at the start value, removed, and the smooth (gate-free) likelihood is maximised; when
the optimum gates a different set the fit is repeated from it (twice at most): a gate
inside the optimisation would make the likelihood jump whenever a frame crosses it.  A
search that stops on a stalled iteration with its gradient far from zero is restarted
from where it stopped (:data:`RESTART_GTOL`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import optimize

#: L-BFGS-B settings of the noise fits (objective: NLL per frame); the optimum matters
#: (docs/decisions/estimation-ml-tolerance.md).
ML_OPTIONS = {"maxiter": 60, "ftol": 1e-6, "gtol": 1e-5, "eps": 1e-4}

#: Bounds of the maximum-likelihood searches (natural units, searched in log space,
#: :func:`log_bounds`), one table for both filters.
NOISE_BOUNDS = {
    "position": {
        "r": (1e-5**2, 0.05**2),  # m^2: 10 um .. 5 cm position noise
        "q_jerk": (1e-10, 1e5),  # m^2/s^5
        "q_harmonic": (1e-14, 1e-1),  # m^2/s
    },
    "tail": {  # pipeline.estimation.tail_beat
        "r": (1e-4**2, 0.05**2),  # m^2: lateral fin-tip noise incl. the beat's shape
        "q_f": (1e-10, 1.0),  # Hz^2/s
        "q_phi": (1e-10, 10.0),  # rad^2/s
        "q_a": (1e-12, 1e-1),  # m^2/s
    },
}

#: Refits when the optimum gates a different set of outliers than its start.
MAX_OUTLIER_REFITS = 2

#: Largest projected gradient (objective: NLL per frame, log parameters) at which a
#: search counts as converged.  L-BFGS-B also stops when one iteration lowers the
#: objective by less than ``ftol`` relative, which a stalled line search does with a
#: gradient still far from zero; such a stop is restarted from where it stopped (a
#: fresh Hessian approximation).  The position fits of the 48 default trials stop at
#: 8e-4 (median) to 5e-3 and gain < 1e-5 per frame from a restart; the two stalled
#: ones seen (a default trial, an unseen-tank trial) stopped at 0.08 and 0.29 and
#: gained 0.34 and 0.16 per frame (docs/decisions/estimation-ml-restart.md).
RESTART_GTOL = 1e-2

#: Restarts of one search at most (:data:`RESTART_GTOL`); they stop once a restart
#: lowers the objective by less than :data:`RESTART_MIN_GAIN` (per frame).
MAX_RESTARTS = 3
RESTART_MIN_GAIN = 1e-7


def log_bounds(bounds: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Natural-unit ``(lo, hi)`` bounds -> the log-space bounds the fits search in."""
    return [(float(np.log(lo)), float(np.log(hi))) for lo, hi in bounds]


@dataclass(frozen=True)
class MLFit:
    """Outcome of :func:`maximise_likelihood`.

    Attributes
    ----------
    theta : ndarray
        log-parameters at the optimum, the fixed ones included.
    converged : bool
        the optimiser's success flag (True when every parameter is fixed).
    rejected : ndarray of bool, shape (N,)
        measurements the gate rejects at the optimum (treated as missing).
    n_evals : int
        likelihood evaluations over all runs.
    """

    theta: np.ndarray
    converged: bool
    rejected: np.ndarray
    n_evals: int


def projected_gradient(res: optimize.OptimizeResult,
                       bounds: list[tuple[float, float]]) -> float:  # fmt: skip
    """Largest component of an L-BFGS-B result's gradient that points into the
    feasible box (components pushing against an active bound do not count); 0 when the
    result carries no gradient."""
    g = getattr(res, "jac", None)
    if g is None:
        return 0.0
    g = np.array(g, dtype=float)
    lo, hi = np.array(bounds, dtype=float).T
    x = np.asarray(res.x, dtype=float)
    g[(x <= lo + 1e-9) & (g > 0)] = 0.0
    g[(x >= hi - 1e-9) & (g < 0)] = 0.0
    return float(np.max(np.abs(g))) if g.size else 0.0


def maximise_likelihood(
    objective: Callable[[np.ndarray], Callable[[np.ndarray], float]],
    outliers: Callable[[np.ndarray], np.ndarray],
    theta0: np.ndarray,
    ok: np.ndarray,
    lbounds: list[tuple[float, float]],
    free: np.ndarray | None = None,
) -> MLFit:
    """Maximise a gate-free likelihood, the outliers found with the dynamic gate.

    Parameters
    ----------
    objective : callable
        ``objective(use)`` returns the function ``theta -> NLL per frame`` of the filter
        fed with the measurements ``use`` (bool, shape (N,)) and no gate.
    outliers : callable
        ``outliers(theta)``: the measurements the dynamic gate rejects at ``theta``.
    theta0 : ndarray
        start log-parameters (inside ``lbounds``); the fixed ones at their values.
    ok : ndarray of bool, shape (N,)
        frames with a measurement.
    lbounds : list of (float, float)
        log-space bounds (:func:`log_bounds`), one per parameter.
    free : ndarray of bool, optional
        the parameters searched (default all); the others keep their ``theta0``.

    Returns
    -------
    MLFit
    """
    n_evals = 0
    free = np.ones(len(theta0), bool) if free is None else np.asarray(free, bool)
    partial = not free.all()

    def full(theta_free: np.ndarray) -> np.ndarray:
        if not partial:
            return theta_free
        theta = np.array(theta0, dtype=float)
        theta[free] = theta_free
        return theta

    bounds = [b for b, f in zip(lbounds, free, strict=True) if f]

    def minimise(theta_start: np.ndarray, use: np.ndarray) -> optimize.OptimizeResult:
        fun = objective(use)

        def counted(theta: np.ndarray) -> float:
            nonlocal n_evals
            n_evals += 1
            return fun(full(theta))

        res = optimize.minimize(counted, theta_start, method="L-BFGS-B", bounds=bounds,
                                options=dict(ML_OPTIONS))
        for _ in range(MAX_RESTARTS):
            if projected_gradient(res, bounds) <= RESTART_GTOL:
                break
            again = optimize.minimize(counted, res.x, method="L-BFGS-B", bounds=bounds,
                                      options=dict(ML_OPTIONS))
            if not again.fun < res.fun - RESTART_MIN_GAIN:
                break
            res = again
        return res

    theta = np.asarray(theta0, dtype=float)
    rejected = outliers(theta)
    if not free.any():
        return MLFit(theta, True, rejected, 0)
    res = minimise(theta[free] if partial else theta0, ok & ~rejected)
    for _ in range(MAX_OUTLIER_REFITS):
        again = outliers(full(res.x))
        if np.array_equal(again, rejected):
            break
        rejected = again
        res = minimise(res.x, ok & ~rejected)
    return MLFit(full(res.x), bool(res.success), rejected, n_evals)
