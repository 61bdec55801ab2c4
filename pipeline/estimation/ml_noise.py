"""Maximum-likelihood noise fitting shared by the position and tail-beat filters.

Both filters fit their measurement and process noise the same way
(:func:`maximise_likelihood`): the parameters are searched in log space with
:func:`scipy.optimize.minimize` (L-BFGS-B, finite-difference gradient) on the innovation
negative log-likelihood of a compiled replica of the filter
(:mod:`pipeline.estimation._kernels`).  Outliers are found with the likelihood's dynamic
gate at the start value, removed, and the smooth (gate-free) likelihood is maximised; when
the optimum gates a different set the fit is repeated from it (twice at most): a gate
inside the optimisation would make the likelihood jump whenever a frame crosses it.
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

    def minimise(theta_start: np.ndarray, use: np.ndarray) -> optimize.OptimizeResult:
        fun = objective(use)

        def counted(theta: np.ndarray) -> float:
            nonlocal n_evals
            n_evals += 1
            return fun(full(theta))

        return optimize.minimize(counted, theta_start, method="L-BFGS-B",
                                 bounds=[b for b, f in zip(lbounds, free, strict=True) if f],
                                 options=dict(ML_OPTIONS))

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
