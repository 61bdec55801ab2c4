"""Numerical core of the gap diagnosis: candidate models simulated and fitted on trials.

A *physics candidate* is the base model plus at most one effect.  Its free parameters are

* global: the base coefficients to refit (those the base identification called
  identifiable) and the effect's ``size`` (0 = base physics);
* per trial: a relative correction ``delta_k`` of the measured tail-beat frequency,
  ``f_k = f_meas,k (1 + delta_k)``, and a start-heading correction, each with a Gaussian
  prior of its measurement uncertainty (:class:`pipeline.gap.options.NuisanceOptions`).

Every candidate, the null included, refines f and the start heading per trial: the model
is driven at the *measured* f, and a typical Kalman error of f alone drifts the simulated
tail beat by more than most effects change it (docs/decisions/gap-frequency-nuisance.md).

The Jacobian is block-sparse: a global parameter moves every trial, a trial's nuisances
only that trial.  :func:`fit_physics` exploits it (one batch of K simulations per global
parameter and one batch for all K frequency nuisances; the heading column is analytic).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares, lsq_linear

from pipeline.gap.options import FitOptions, NuisanceOptions
from pipeline.identification.experiment import Experiment
from pipeline.identification.greybox import simulate_experiment
from pipeline.model.params import FishParams

#: signals the diagnosis fits and scores
SIGNALS = ("vx", "vy")
#: relative forward-difference step (as the identification stage: the RK4 residual is a
#: smooth function of the parameters, 1e-4 is far above its round-off)
DIFF_STEP = 1e-4
#: residual standing in for a diverged simulation sample, in sigma units
DIVERGED_RESIDUAL = 30.0
#: fitted size range of the null's (absent) effect
DEFAULT_SIZE_BOUNDS = (0.0, 24.0)


# ----------------------------------------------------------------------------- model
@dataclass(frozen=True)
class ModelSpec:
    """Which physics a candidate simulates: base + one contract effect (or none).

    Attributes
    ----------
    effect : contract effect name or None (the null candidate)
    refit : base coefficients refitted together with the effect
    fixed : the other coefficients (from the base identification)
    size_bounds : fitted range of the effect's size
    hooks : how the effect enters a simulation: a class with the classmethods
        ``interpolate_below(effect)``, ``extensions(exp, effect, size)`` and
        ``observe(exp, out, effect, size)`` (a :class:`pipeline.gap.candidates.PhysicsCandidate`)
    """

    effect: str | None
    refit: tuple[str, ...]
    fixed: dict[str, float]
    size_bounds: tuple[float, float] = DEFAULT_SIZE_BOUNDS
    hooks: Any = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.effect is not None and self.hooks is None:
            raise ValueError(f"ModelSpec({self.effect!r}): an effect needs its hooks")

    @property
    def global_names(self) -> list[str]:
        return list(self.refit) + ([] if self.effect is None else ["size"])

    def coefficients(self, theta: np.ndarray) -> dict[str, float]:
        coefs = dict(self.fixed)
        for name, v in zip(self.refit, theta[: len(self.refit)], strict=True):
            coefs[name] = float(v)
        return coefs

    def size(self, theta: np.ndarray) -> float:
        return float(theta[len(self.refit)]) if self.effect is not None else 0.0


def rotate_outputs(exp: Experiment, out: dict[str, np.ndarray], heading: float) -> None:
    """Rotate a simulated trial by ``heading`` (rad) about its start point, in place.

    The base dynamics are invariant under rotation, so a start-heading error is exactly
    a rotation of the whole simulated trial: no re-simulation is needed.
    """
    if heading == 0.0:
        return
    c, s_ = math.cos(heading), math.sin(heading)
    x0, y0 = exp.initial_pose[0], exp.initial_pose[1]
    dx, dy = out["x0"] - x0, out["y0"] - y0
    out["x0"], out["y0"] = x0 + c * dx - s_ * dy, y0 + s_ * dx + c * dy
    vx, vy = out["vx"], out["vy"]
    out["vx"], out["vy"] = c * vx - s_ * vy, s_ * vx + c * vy
    if "theta0" in out:
        out["theta0"] = out["theta0"] + heading


def simulate_candidate(
    exp: Experiment,
    spec: ModelSpec,
    theta: np.ndarray,
    delta: float = 0.0,
    params: FishParams | None = None,
    heading: float = 0.0,
) -> tuple[dict[str, np.ndarray], bool]:
    """Outputs of ``exp`` under candidate ``spec`` at global parameters ``theta``.

    ``delta`` is the trial's relative tail-beat-frequency correction, ``heading`` its
    start-heading correction (rad).
    """
    coefs = spec.coefficients(theta)
    size = spec.size(theta)
    e = exp if delta == 0.0 else dataclasses.replace(
        exp, tail_beat_frequency=exp.tail_beat_frequency * (1.0 + delta))
    hooks = spec.hooks if spec.effect is not None else None
    stiff = hooks.interpolate_below(spec.effect) if hooks is not None else 0.0
    if 0.0 < size < stiff:
        # an effect stiff at small sizes (a lag far below the RK4 step is unstable for
        # tau < h / 2.8): between size 0 (base physics, exact) and ``stiff`` the response
        # is interpolated linearly -- continuous, exact at both ends, and first-order right
        th0, th1 = theta.copy(), theta.copy()
        th0[len(spec.refit)] = 0.0
        th1[len(spec.refit)] = stiff
        a, d0 = simulate_candidate(exp, spec, th0, delta, params, heading)
        b, d1 = simulate_candidate(exp, spec, th1, delta, params, heading)
        w = size / stiff
        return {k: (1 - w) * a[k] + w * b[k] for k in a}, d0 or d1
    exts = hooks.extensions(exp, spec.effect, size) if hooks is not None else []
    out, diverged = simulate_experiment(e, coefs, params=params, extensions=exts)
    rotate_outputs(exp, out, heading)
    if hooks is not None:
        hooks.observe(exp, out, spec.effect, size)
    return out, diverged


def _sigma(exp: Experiment, name: str) -> np.ndarray:
    s = np.asarray(exp.stds[name], float)
    # a zero/NaN std would give infinite weight; floor at 10 % of the median
    med = float(np.nanmedian(s)) if np.isfinite(s).any() else 1e-3
    return np.where(np.isfinite(s) & (s > 0.1 * med), s, max(med, 1e-4))


def residuals(exp: Experiment, sim: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """measured - simulated, per signal (NaN where the simulation diverged)."""
    return {s: exp.outputs[s] - sim[s] for s in SIGNALS}


def lag1(r: np.ndarray) -> float:
    """Lag-1 autocorrelation of the finite samples, clipped to [0, 0.98]."""
    r = r[np.isfinite(r)]
    if r.size < 3:
        return 0.0
    r = r - r.mean()
    den = float(r @ r)
    rho = float(r[:-1] @ r[1:]) / den if den > 0 else 0.0
    return min(max(rho, 0.0), 0.98)


def weighted_residual(exp: Experiment, sim: dict[str, np.ndarray]) -> np.ndarray:
    """(sim - meas) / sigma for the fitted signals, concatenated; divergence penalised."""
    blocks = []
    for name in SIGNALS:
        r = (sim[name] - exp.outputs[name]) / _sigma(exp, name)
        blocks.append(np.where(np.isfinite(r), r, DIVERGED_RESIDUAL))
    return np.concatenate(blocks)


def _sim_task(args) -> np.ndarray:
    exp, spec, theta, delta, params, heading = args
    sim, _ = simulate_candidate(exp, spec, theta, delta, params, heading)
    return weighted_residual(exp, sim), sim


def heading_column(exp: Experiment, sim: dict[str, np.ndarray]) -> np.ndarray:
    # d(residual)/d(heading): the rotation's derivative, (-vy, vx) over the sigmas
    # (positions are not fitted); non-finite samples do not react
    col = np.concatenate([-sim["vy"] / _sigma(exp, "vx"), sim["vx"] / _sigma(exp, "vy")])
    return np.nan_to_num(col)


# ----------------------------------------------------------------------------- fit
@dataclass
class PhysicsFit:
    """Result of :func:`fit_physics`.

    Parameter vector order: the globals (``spec.global_names``), then K relative
    frequency corrections, then K start-heading corrections (rad).  Jacobian rows: the
    data of all trials, then 2K prior rows.
    """

    spec: ModelSpec
    theta: np.ndarray
    delta: np.ndarray
    heading: np.ndarray
    jacobian: np.ndarray
    residual: np.ndarray
    row_trial: np.ndarray  # trial index of every row (priors: their trial)
    lower: np.ndarray
    upper: np.ndarray
    cost: float
    nfev: int
    n_simulations: int
    info: dict = field(default_factory=dict)

    @property
    def n_global(self) -> int:
        return self.theta.size

    @property
    def n_data(self) -> int:
        return int(self.residual.size - 2 * self.delta.size)


def diff_steps(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return DIFF_STEP * np.maximum(np.abs(x), 1e-2 * (hi - lo))


def _start_and_bounds(K: int, theta0, lower, upper, delta0, heading0, freq_rel_std,
                      nu: NuisanceOptions) -> tuple[np.ndarray, ...]:
    """Start, bounds and prior stds of [globals, K frequency, K heading corrections]."""
    sd = np.full(K, nu.freq_rel_std) if freq_rel_std is None else np.asarray(freq_rel_std)
    sh = np.full(K, nu.heading_std_rad)
    nb = nu.bound_stds
    lo = np.concatenate([np.asarray(lower, float), -nb * sd, -nb * sh])
    hi = np.concatenate([np.asarray(upper, float), nb * sd, nb * sh])
    x0 = np.concatenate([np.asarray(theta0, float),
                         np.zeros(K) if delta0 is None else np.asarray(delta0, float),
                         np.zeros(K) if heading0 is None else np.asarray(heading0, float)])
    margin = 1e-3 * (hi - lo)
    return np.clip(x0, lo + margin, hi - margin), lo, hi, np.concatenate([sd, sh])


def fit_physics(
    experiments: Sequence[Experiment],
    spec: ModelSpec,
    theta0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    delta0: np.ndarray | None = None,
    heading0: np.ndarray | None = None,
    freq_rel_std: np.ndarray | None = None,
    nuisance: NuisanceOptions | None = None,
    max_nfev: int = 8,
    params: FishParams | None = None,
) -> PhysicsFit:
    """Least-squares fit of a physics candidate's global parameters and trial nuisances.

    Parameters
    ----------
    experiments : trials fitted jointly
    spec : the candidate
    theta0, lower, upper : start and bounds of the global parameters (``spec.global_names``)
    delta0, heading0 : starts of the per-trial frequency and heading corrections
    freq_rel_std : prior std of each relative frequency correction
        (default ``nuisance.freq_rel_std``)
    nuisance : priors and bounds of the corrections (default :class:`NuisanceOptions`)
    max_nfev : cap on residual evaluations (trf iterations); candidates start from the
        null fit, so a few Gauss-Newton steps suffice for effects of a few noise floors
    params : the model's fixed physical parameters

    Returns
    -------
    PhysicsFit
    """
    exps = list(experiments)
    K = len(exps)
    p = len(theta0)
    x0, lo, hi, prior_sd = _start_and_bounds(K, theta0, lower, upper, delta0, heading0,
                                             freq_rel_std, nuisance or NuisanceOptions())
    counter = {"sims": 0}
    cache: dict[tuple, list] = {}

    def task(x: np.ndarray, k: int, th: np.ndarray | None = None, df: float | None = None):
        return _sim_task((exps[k], spec, x[:p] if th is None else th,
                          float(x[p + k] if df is None else df), params,
                          float(x[p + K + k])))

    def blocks(x: np.ndarray) -> list:
        key = tuple(np.round(x, 14))
        if key not in cache:
            cache.clear()
            cache[key] = [task(x, k) for k in range(K)]
            counter["sims"] += K
        return cache[key]

    def fun(x: np.ndarray) -> np.ndarray:
        return np.concatenate([*(r for r, _ in blocks(x)), x[p:] / prior_sd])

    def jac(x: np.ndarray) -> np.ndarray:
        b0 = blocks(x)
        sizes = [len(r) for r, _ in b0]
        n = sum(sizes)
        offs = np.cumsum([0] + sizes)
        J = np.zeros((n + 2 * K, p + 2 * K))
        steps = diff_steps(x, lo, hi)
        for j in range(p):
            xj = x.copy()
            sgn = 1.0 if x[j] + steps[j] <= hi[j] else -1.0
            xj[j] += sgn * steps[j]
            for k in range(K):
                rk, _ = task(x, k, th=xj[:p])
                J[offs[k]:offs[k + 1], j] = (rk - b0[k][0]) / (sgn * steps[j])
            counter["sims"] += K
        for k in range(K):
            jj = p + k
            sgn = 1.0 if x[jj] + steps[jj] <= hi[jj] else -1.0
            rk, _ = task(x, k, df=x[jj] + sgn * steps[jj])
            J[offs[k]:offs[k + 1], jj] = (rk - b0[k][0]) / (sgn * steps[jj])
            J[offs[k]:offs[k + 1], p + K + k] = heading_column(exps[k], b0[k][1])
        counter["sims"] += K
        J[n + np.arange(2 * K), p + np.arange(2 * K)] = 1.0 / prior_sd
        return J

    sol = least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                        max_nfev=max_nfev, ftol=1e-6, xtol=1e-6, gtol=1e-8)
    r = fun(sol.x)
    J = sol.jac if sol.jac.shape == (r.size, x0.size) else jac(sol.x)
    sizes = [len(rr) for rr, _ in blocks(sol.x)]
    row_trial = np.concatenate([np.full(sz, k) for k, sz in enumerate(sizes)]
                               + [np.arange(K), np.arange(K)])
    return PhysicsFit(spec=spec, theta=sol.x[:p].copy(), delta=sol.x[p:p + K].copy(),
                      heading=sol.x[p + K:].copy(), jacobian=np.asarray(J), residual=r,
                      row_trial=row_trial, lower=lo, upper=hi, cost=float(sol.cost),
                      nfev=int(sol.nfev), n_simulations=counter["sims"],
                      info={"status": int(sol.status), "message": str(sol.message)})


def loo_parameters(fit: PhysicsFit, k: int, free: Sequence[int] | None = None, *,
                   damping: float | None = None) -> tuple[np.ndarray, float, float]:
    """Global parameters refitted without trial ``k``, and trial k's own nuisances.

    One damped, bounded Gauss-Newton step from the pooled solution on the other trials'
    rows (the approximate leave-one-out of linearised least squares): dropping one of
    several trials moves the optimum by a small step in which the model is linear, so
    this equals a refit to first order at the cost of a linear solve instead of a few
    hundred simulations.  The held-out trial's frequency and heading corrections are
    then fitted on its own data with the training parameters held fixed: they are
    measured *inputs* of the trial (like its start position), not model parameters.
    ``damping``: the step's Marquardt damping (default :attr:`FitOptions.loo_damping`).

    Returns
    -------
    theta, delta_k, heading_k
    """
    p = fit.n_global
    K = fit.delta.size
    J, r = fit.jacobian, fit.residual
    train = fit.row_trial != k
    glob = list(range(p)) if free is None else list(free)
    own = [p + k, p + K + k]
    keep = glob + [j for j in range(p, p + 2 * K) if j not in own]
    x = np.concatenate([fit.theta, fit.delta, fit.heading])
    lo, hi = fit.lower[keep] - x[keep], fit.upper[keep] - x[keep]
    Jt = J[np.ix_(train, keep)]
    # scale columns by the full-data curvature (Marquardt) so the solve is well
    # conditioned, and damp the step in that metric
    cn = np.linalg.norm(J[:, keep], axis=0)
    cn = np.where(cn > 0, cn, 1.0)
    lam = FitOptions().loo_damping if damping is None else damping
    A = np.vstack([Jt / cn, math.sqrt(lam) * np.eye(len(keep))])
    b = np.concatenate([-r[train], np.zeros(len(keep))])
    lo_s, hi_s = lo * cn, hi * cn
    hi_s = np.maximum(hi_s, lo_s + 1e-15)
    res = lsq_linear(A, b, bounds=(lo_s, hi_s), method="bvls", lsmr_tol="auto")
    step = np.zeros(p + 2 * K)
    step[keep] = res.x / cn
    theta = fit.theta + step[:p]
    # held-out trial's nuisances: 2-D linearised fit on its own rows (data + priors)
    rows = fit.row_trial == k
    Jk = J[np.ix_(rows, own)]
    rk = r[rows] + J[np.ix_(rows, list(range(p)))] @ step[:p]
    dn, *_ = np.linalg.lstsq(Jk, -rk, rcond=None)
    dk = float(np.clip(fit.delta[k] + dn[0], fit.lower[p + k], fit.upper[p + k]))
    hk = float(np.clip(fit.heading[k] + dn[1], fit.lower[p + K + k], fit.upper[p + K + k]))
    return theta, dk, hk

