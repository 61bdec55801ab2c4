"""The candidate library of the gap diagnosis (scikit-learn style estimators).

Every candidate explains the measured Vx, Vy of a set of trials; after ``fit`` it holds,
per trial, its in-sample residual (for the BIC) and its *held-out* residual (for the
ranking):

* :class:`PhysicsCandidate` -- the base model (``effect=None``: the null candidate) or
  the base model plus one contract effect from :mod:`pipeline.model.effects`, its size
  fitted with the identifiable base coefficients and the per-trial frequency nuisance
  (:mod:`pipeline.gap.core`).  Held out: leave one trial (= one regime: build x xi)
  out, by the linearised refit :func:`pipeline.gap.core.loo_parameters`, then simulated.
* :class:`WaveCandidate` -- ``wave_disturbance``.  Wall waves have random phases: no
  deterministic refit predicts them on another trial from the drive alone.  Their yaw
  torque turns the robot (on the virtual tank 60-94 % of the wave's Vy response lies
  below 0.3 Hz: the swimming direction wanders), and the heading is measured: the
  candidate rotates the null model's velocity by the cycle-averaged measured-minus-model
  heading, through a first-order lag (the robot swims where it points: gain 1).  One
  pooled parameter (the lag), held out like any deterministic candidate; a current or
  a lens error moves the robot without turning it so, and the two are told apart.
  (Session 2 modelled the wave as per-trial 0.3-1.3 Hz sinusoids: it found 0 of 6 wave
  folders, their response being mostly below the band, and it had to be charged for
  the measurement noise it interpolated.)
* :class:`CatchAllCandidate` -- the flexible alternative: sparse regression, pooled
  over trials, of the null residual on tail-beat-phase harmonics x (1, speed, f, xi,
  Ks), speed polynomials and the start-up transient, tank position and position x
  velocity terms and the measured turn, features chosen by leave-one-trial-out
  prediction; then per-trial tail-beat harmonics, cross-validated over alternating
  cycles.  Held out: the regression fitted on the other trials.  When it closes much
  more of the gap than any named effect the gap is real but "unknown".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import lfilter

from pipeline.gap.core import (
    DEFAULT_FREQ_REL_STD,
    DEFAULT_SIZE_BOUNDS,
    SIGNALS,
    SIZE_BOUNDS,
    ModelSpec,
    PhysicsFit,
    fit_physics,
    loo_parameters,
    simulate_candidate,
    weighted_residual,
)
from pipeline.identification.experiment import Experiment
from pipeline.model.params import FishParams

#: sizes scanned for the start of an effect fit
SIZE_SCAN = {"default": (0.3, 1.0, 2.0, 4.0, 8.0, 16.0),
             "camera_distortion": (-4.0, -1.0, 0.5, 2.0, 6.0, 16.0)}
#: the wall-wave band (Hz) of the WHERE analysis: below every tail-beat frequency of
#: the robot (1.4-2.2 Hz)
BAND_HZ = (0.3, 1.3)


def _residuals(exp: Experiment, sim: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """measured - simulated, per signal (NaN where the simulation diverged)."""
    return {s: exp.outputs[s] - sim[s] for s in SIGNALS}


class _Candidate:
    """Shared scoring of fitted candidates."""

    name: str = "candidate"

    def score(self, experiments: Sequence[Experiment]) -> float:
        """Negative RMSE (m/s) of Vx, Vy on ``experiments`` (greater is better)."""
        sq, n = 0.0, 0
        for e in experiments:
            pred = self.predict(e)
            for s in SIGNALS:
                r = e.outputs[s] - pred[s]
                r = r[np.isfinite(r)]
                sq += float(r @ r)
                n += r.size
        return -math.sqrt(sq / max(n, 1))


# ----------------------------------------------------------------------------- physics
class PhysicsCandidate(_Candidate):
    """Base model (+ one contract effect) refitted on trials.

    Parameters
    ----------
    effect : contract effect name, or None for the null candidate
    refit : base coefficients fitted (with the effect's size)
    coefficients : all eight base coefficients (start values; the others stay fixed)
    bounds : name -> (lower, upper) of the refitted coefficients
    size_start : start of the effect's size (None: the best of a coarse scan)
    freq_rel_std : per-trial prior std of the relative frequency correction
    delta_start : per-trial start of the frequency correction (e.g. the null fit's)
    max_nfev : iteration cap of the fit
    params : the model's fixed physical parameters

    Attributes
    ----------
    fit_ : :class:`pipeline.gap.core.PhysicsFit`
    coefficients_ : the eight coefficients after the fit
    size_ : fitted effect size (0 for the null)
    frequency_correction_ : trial id -> relative correction of f
    heading_correction_ : trial id -> start-heading correction (rad)
    insample_residuals_, heldout_residuals_ : trial id -> {signal: measured - model}
    n_params_ : global parameters + two nuisances (frequency, heading) per trial
    """

    def __init__(
        self,
        effect: str | None = None,
        *,
        refit: Sequence[str] = (),
        coefficients: dict[str, float] | None = None,
        bounds: dict[str, tuple[float, float]] | None = None,
        size_start: float | None = None,
        freq_rel_std: Sequence[float] | None = None,
        delta_start: Sequence[float] | None = None,
        heading_start: Sequence[float] | None = None,
        max_nfev: int = 8,
        params: FishParams | None = None,
    ) -> None:
        self.effect = effect
        self.refit = tuple(refit)
        self.coefficients = coefficients
        self.bounds = bounds
        self.size_start = size_start
        self.freq_rel_std = freq_rel_std
        self.delta_start = delta_start
        self.heading_start = heading_start
        self.max_nfev = max_nfev
        self.params = params

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.effect or "null"

    def _spec(self) -> ModelSpec:
        params = self.params or FishParams()
        coefs = dict(self.coefficients or params.hydro.values("identified"))
        return ModelSpec(self.effect, self.refit, coefs,
                         SIZE_BOUNDS.get(self.effect or "", DEFAULT_SIZE_BOUNDS))

    def _start_size(self, exps: Sequence[Experiment], spec: ModelSpec,
                    theta0: list[float]) -> float:
        # a coarse scan of the size (base coefficients and nuisances at their starts):
        # a few Gauss-Newton steps from 0.5 do not reach a large, nonlinear effect
        # (a servo lag of 4x is a phase lag of ~1 rad); 4 x K cheap simulations
        if self.size_start is not None:
            return float(self.size_start)
        grid = SIZE_SCAN.get(self.effect, SIZE_SCAN["default"])
        d0 = np.zeros(len(exps)) if self.delta_start is None else np.asarray(self.delta_start)
        h0 = (np.zeros(len(exps)) if self.heading_start is None
              else np.asarray(self.heading_start))
        costs = []
        for z in grid:
            th = np.array([*theta0, z], float)
            c = 0.0
            for k, e in enumerate(exps):
                sim, _ = simulate_candidate(e, spec, th, float(d0[k]), self.params,
                                            float(h0[k]))
                c += float(np.sum(weighted_residual(e, sim) ** 2))
            costs.append(c)
        return float(grid[int(np.argmin(costs))])

    def fit(self, experiments: Sequence[Experiment], *, heldout: bool = True
            ) -> PhysicsCandidate:
        """Fit on ``experiments``; with ``heldout`` also the leave-one-trial-out residuals."""
        exps = list(experiments)
        params = self.params or FishParams()
        spec = self._spec()
        table = params.hydro.coefficients
        bnd = {k: (table[k].lower, table[k].upper) for k in spec.refit}
        bnd.update(self.bounds or {})
        theta0 = [spec.fixed[k] for k in spec.refit]
        lo = [bnd[k][0] for k in spec.refit]
        hi = [bnd[k][1] for k in spec.refit]
        if self.effect is not None:
            a, b = spec.size_bounds
            theta0.append(min(max(self._start_size(exps, spec, theta0), a), b))
            lo.append(a)
            hi.append(b)
        fit = fit_physics(exps, spec, np.array(theta0, float), np.array(lo, float),
                          np.array(hi, float), delta0=self.delta_start,
                          heading0=self.heading_start,
                          freq_rel_std=self.freq_rel_std, max_nfev=self.max_nfev,
                          params=self.params)
        self.fit_: PhysicsFit = fit
        self.spec_ = spec
        self.trial_ids_ = [e.trial_id for e in exps]
        self.coefficients_ = spec.coefficients(fit.theta)
        self.size_ = spec.size(fit.theta)
        self.frequency_correction_ = dict(zip(self.trial_ids_, fit.delta.tolist(), strict=True))
        self.heading_correction_ = dict(zip(self.trial_ids_, fit.heading.tolist(), strict=True))
        self.n_params_ = fit.n_global + 2 * len(exps)
        self.n_global_ = fit.n_global
        self.insample_residuals_ = {}
        self.predictions_ = {}
        for k, e in enumerate(exps):
            sim, _ = simulate_candidate(e, spec, fit.theta, float(fit.delta[k]), self.params,
                                        float(fit.heading[k]))
            self.predictions_[e.trial_id] = sim
            self.insample_residuals_[e.trial_id] = _residuals(e, sim)
        self.heldout_residuals_ = {}
        self.heldout_params_ = {}
        if heldout:
            self.refresh_heldout(exps)
        else:
            self.heldout_residuals_ = dict(self.insample_residuals_)
        return self

    def refresh_heldout(self, experiments: Sequence[Experiment],
                        free: Sequence[str] | None = None) -> PhysicsCandidate:
        """(Re)compute the leave-one-trial-out residuals, moving only ``free`` globals.

        The null is fitted with all coefficients but held out with the same subset the
        effect candidates refit, so that the comparison is not biased by the null
        overfitting its weakly determined coefficients on each fold.
        """
        exps = list(experiments)
        fit, spec = self.fit_, self.spec_
        names = spec.global_names
        idx = None if free is None else [names.index(n) for n in free if n in names]
        self.heldout_residuals_, self.heldout_params_ = {}, {}
        if len(exps) > 1:
            for k, e in enumerate(exps):
                theta, dk, hk = loo_parameters(fit, k, idx)
                sim, _ = simulate_candidate(e, spec, theta, dk, self.params, hk)
                self.heldout_residuals_[e.trial_id] = _residuals(e, sim)
                self.heldout_params_[e.trial_id] = {
                    "theta": dict(zip(spec.global_names, theta.tolist(), strict=True)),
                    "frequency_correction": dk, "heading_correction": hk}
        else:
            self.heldout_residuals_ = dict(self.insample_residuals_)
        return self

    def evaluate_heldout(self, experiments: Sequence[Experiment],
                         freq_rel_std: Sequence[float] | None = None) -> PhysicsCandidate:
        """Residuals on trials the candidate was *not* fitted on (pure held-out trials).

        The fitted global parameters are kept; only the trial's own inputs -- its
        tail-beat-frequency and start-heading corrections, measured nuisances like the
        start position -- are fitted on its data: one linearised (Gauss-Newton) step
        with the same priors as in the fit, from zero.  Three simulations per trial
        (start, frequency difference, result; the heading column is analytic), against
        a few hundred for a refit: this is what lets the candidates be fitted on a
        subset of a large folder and still be scored on every trial.

        The results are added to ``insample_residuals_`` (the corrections are the only
        thing fitted to these trials), ``heldout_residuals_``, ``predictions_`` and
        the correction dicts; ``trial_ids_`` stays the fitted trials.
        """
        from pipeline.gap.core import (
            FREQ_BOUND_STDS,
            HEADING_STD_RAD,
            _heading_column,
            _steps,
        )

        spec, theta = self.spec_, self.fit_.theta
        exps = list(experiments)
        sds = (np.full(len(exps), DEFAULT_FREQ_REL_STD) if freq_rel_std is None
               else np.asarray(freq_rel_std, float))
        for e, sd in zip(exps, sds, strict=True):
            sim0, _ = simulate_candidate(e, spec, theta, 0.0, self.params, 0.0)
            r0 = weighted_residual(e, sim0)
            lo = np.array([-FREQ_BOUND_STDS * sd, -FREQ_BOUND_STDS * HEADING_STD_RAD])
            hi = -lo
            h = float(_steps(np.zeros(1), lo[:1], hi[:1])[0])
            sim1, _ = simulate_candidate(e, spec, theta, h, self.params, 0.0)
            J = np.stack([(weighted_residual(e, sim1) - r0) / h, _heading_column(e, sim0)],
                         axis=1)
            # the priors as extra rows: (delta / sd, heading / heading_std)
            A = np.vstack([J, np.diag([1.0 / sd, 1.0 / HEADING_STD_RAD])])
            b = np.concatenate([-r0, np.zeros(2)])
            x, *_ = np.linalg.lstsq(A, b, rcond=None)
            dk, hk = (float(v) for v in np.clip(x, lo, hi))
            sim, _ = simulate_candidate(e, spec, theta, dk, self.params, hk)
            res = _residuals(e, sim)
            tid = e.trial_id
            self.predictions_[tid] = sim
            self.insample_residuals_[tid] = res
            self.heldout_residuals_[tid] = res
            self.frequency_correction_[tid] = dk
            self.heading_correction_[tid] = hk
            self.heldout_params_[tid] = {
                "theta": dict(zip(spec.global_names, theta.tolist(), strict=True)),
                "frequency_correction": dk, "heading_correction": hk, "fitted_on": False}
        return self

    def predict(self, experiment: Experiment) -> dict[str, np.ndarray]:
        """Outputs of ``experiment`` (its fitted frequency correction if it was fitted)."""
        d = self.frequency_correction_.get(experiment.trial_id, 0.0)
        h = self.heading_correction_.get(experiment.trial_id, 0.0)
        sim, _ = simulate_candidate(experiment, self.spec_, self.fit_.theta, d, self.params, h)
        return sim

    def identifiable_(self, rel_std: float = 0.10) -> tuple[list[str], dict[str, float | None]]:
        """Refitted coefficients pinned to ``rel_std`` (autocorrelation-corrected local std).

        Same criterion as the identification stage's report: interior, and the local
        std inflated by sqrt((1 + rho1) / (1 - rho1)) at most ``rel_std`` of the value.
        """
        fit = self.fit_
        p = fit.n_global
        J = fit.jacobian
        n = fit.n_data
        s2 = 2.0 * fit.cost / max(n - J.shape[1], 1)
        cov = s2 * np.linalg.pinv(J.T @ J, rcond=1e-12)
        rho = lag1(np.concatenate([np.concatenate([r[s] for s in SIGNALS])
                                    for r in self.insample_residuals_.values()]))
        infl = math.sqrt((1 + rho) / (1 - rho))
        out, stds = [], {}
        span = fit.upper[:p] - fit.lower[:p]
        for i, name in enumerate(self.spec_.global_names):
            v = fit.theta[i]
            at_bound = min(v - fit.lower[i], fit.upper[i] - v) <= 1e-3 * span[i]
            sd = math.sqrt(max(cov[i, i], 0.0)) * infl
            stds[name] = None if at_bound else sd
            if name != "size" and not at_bound and sd <= rel_std * abs(v):
                out.append(name)
        return out, stds


def lag1(r: np.ndarray) -> float:
    """Lag-1 autocorrelation of the finite samples, clipped to [0, 0.98]."""
    r = r[np.isfinite(r)]
    if r.size < 3:
        return 0.0
    r = r - r.mean()
    den = float(r @ r)
    rho = float(r[:-1] @ r[1:]) / den if den > 0 else 0.0
    return min(max(rho, 0.0), 0.98)


# ----------------------------------------------------------------------------- band model
def wall_distance(exp: Experiment) -> np.ndarray:
    """Distance (m) of the measured head position to the nearest tank wall."""
    L, W = exp.extra.get("tank_size_m", (5.0, 4.0))
    x, y = exp.outputs["x0"], exp.outputs["y0"]
    return np.maximum(np.minimum.reduce([x, L - x, y, W - y]), 0.0)


def _ridge(X: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    m = np.isfinite(y) & np.all(np.isfinite(X), axis=1)
    X, y = X[m], y[m]
    A = X.T @ X
    return np.linalg.solve(A + lam * np.trace(A) / max(A.shape[0], 1) * np.eye(A.shape[0]),
                           X.T @ y)


#: default relative ridge of the per-trial harmonic fit: keeps the normal matrix of a
#: short trial well conditioned without shrinking a real harmonic noticeably
BAND_RIDGE = 1e-2


def noise_band_fraction(rho: float, band: tuple[float, float] = BAND_HZ,
                        dt: float = 1.0 / 30.0) -> float:
    """Fraction of an AR(1) noise's variance (lag-1 correlation ``rho``) in ``band``.

    The WHERE analysis compares a residual's in-band power with this expected share of
    the noise floor: correlated noise alone puts this much power in the band.
    """
    w = np.linspace(0.0, np.pi, 4001)
    S = (1 - rho**2) / (1 - 2 * rho * np.cos(w) + rho**2)
    f = w / (2 * np.pi * dt)
    m = (f >= band[0]) & (f <= band[1])
    return float(np.trapezoid(S * m, w) / np.trapezoid(S, w))


#: the measured-minus-model heading is averaged over this many tail-beat cycles: the
#: head yaws at f in the measurement and in the model alike (the difference of those
#: yaws is model error at f, which the harmonic terms own); a disturbance that turns
#: the robot acts on longer time scales
HEADING_AVERAGE_CYCLES = 1.0
#: time constants (s) tried for the lag of the swimming direction behind a turned
#: heading (the body's sideslip relaxes through lateral drag and added mass)
TURN_LAGS_S = (0.0, 0.1, 0.2, 0.4, 0.8)


def heading_deviation(exp: Experiment, sim: dict[str, np.ndarray]) -> np.ndarray | None:
    """Cycle-averaged measured minus simulated heading (rad), or None without a heading.

    A disturbance that turns the robot (wall waves on the yaw, paper section 4) shows in
    the measured heading; an effect that moves it without turning it (a current, a lens
    error) does not.  This is what separates the two in a Vy residual.
    """
    if exp.heading is None or "theta0" not in sim:
        return None
    d = np.asarray(exp.heading, float) - np.asarray(sim["theta0"], float)
    ok = np.isfinite(d)
    if ok.sum() < 3:
        return None
    d = np.interp(np.arange(d.size), np.flatnonzero(ok), d[ok])
    d -= 2 * np.pi * np.round(np.median(d) / (2 * np.pi))
    n = max(1, int(round(HEADING_AVERAGE_CYCLES / (exp.tail_beat_frequency * exp.dt))))
    n = min(n | 1, d.size)  # odd: a centred window (an even one lags by half a sample)
    return uniform_filter1d(d, size=n, mode="nearest")


def _lagged(x: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """First-order lag (time constant ``tau``) of ``x``, started at its first value."""
    if tau <= 0:
        return x
    a = math.exp(-dt / tau)
    return lfilter([1 - a], [1, -a], x, zi=[a * x[0]])[0]


def turn_regressor(exp: Experiment, sim: dict[str, np.ndarray], tau: float, *,
                   deviation: np.ndarray | None = None) -> dict[str, np.ndarray] | None:
    """Velocity change per unit gain when the swimming direction follows the measured
    turn: (-vy, vx) of the model times the lagged heading deviation (small angles).

    ``deviation``: :func:`heading_deviation` of ``exp`` and ``sim`` when already
    computed (several lags of one trial).
    """
    d = heading_deviation(exp, sim) if deviation is None else deviation
    if d is None:
        return None
    d = _lagged(d, tau, exp.dt)
    return {"vx": -np.nan_to_num(sim["vy"]) * d, "vy": np.nan_to_num(sim["vx"]) * d}


def _turn_regressors(exp: Experiment, sim: dict[str, np.ndarray], lags: Sequence[float]
                     ) -> dict[float, dict[str, np.ndarray]] | None:
    """:func:`turn_regressor` at each of ``lags`` (one heading deviation for all)."""
    d = heading_deviation(exp, sim)
    if d is None:
        return None
    return {tau: turn_regressor(exp, sim, tau, deviation=d) for tau in lags}


class WaveCandidate(_Candidate):
    """``wave_disturbance`` as a disturbance that turns the robot, seen in its heading.

    Wall waves have random phases: no deterministic refit predicts them on another
    trial from the drive alone.  But the yaw torque they exert turns the robot, and
    the heading is measured: the swimming direction then follows the measured
    heading's deviation from the model's, ``dv = g (R(psi_lag) - I) v_model`` with
    ``psi_lag`` that deviation (cycle-averaged, :func:`heading_deviation`) through a
    first-order lag.  The lag is a pooled parameter, fitted by least squares on the
    null's residuals of the trials the null was fitted on; held out: fitted without
    the trial (those trials) or on all of them (the others).  The gain is 1 -- a turned
    robot swims where it points -- unless ``fit_gain``: fitted, it is 1.03-1.05 on the
    virtual tank's wave folders, but 1.8 on a current's (a cross-flow also weathervanes
    the robot, while the drift, not the turn, moves it sideways), and a free gain let
    the turn model take 0.6 of a current's gap.  A current or a lens error moves the
    robot without turning it as the turn predicts, so this candidate cannot take their
    Vy residual.

    Parameters
    ----------
    base : a fitted null :class:`PhysicsCandidate`
    fit_gain : keyword-only; fit the gain (one more parameter) instead of 1

    Attributes
    ----------
    gain_, lag_s_ : the gain (1 unless fitted) and the fitted lag
    insample_residuals_, heldout_residuals_ : trial id -> {signal: residual}
    n_params_ : the base's plus 1 (the lag; 2 with ``fit_gain``)
    amplitude_ : trial id -> RMS of the fitted turn response per signal (m/s)
    """

    name = "wave_disturbance"

    def __init__(self, base: PhysicsCandidate, *, fit_gain: bool = False) -> None:
        self.base = base
        self.fit_gain = fit_gain

    def _gain_and_sse(self, regs: list[dict[str, np.ndarray]],
                      res: list[dict[str, np.ndarray]]) -> tuple[float, float]:
        num = den = sse0 = 0.0
        for a, r in zip(regs, res, strict=True):
            for s in SIGNALS:
                m = np.isfinite(r[s])
                num += float(a[s][m] @ r[s][m])
                den += float(a[s][m] @ a[s][m])
                sse0 += float(r[s][m] @ r[s][m])
        g = (num / den if den > 0 else 0.0) if self.fit_gain else 1.0
        return g, sse0 - 2 * g * num + g * g * den  # gain and the SSE at it

    def fit(self, experiments: Sequence[Experiment]) -> WaveCandidate:
        exps = list(experiments)
        base = self.base
        fitted = set(getattr(base, "trial_ids_", None) or [e.trial_id for e in exps])
        # trial id -> lag -> regressor (None: no measured heading)
        regs = {e.trial_id: _turn_regressors(e, base.predictions_[e.trial_id], TURN_LAGS_S)
                for e in exps}
        train = [e for e in exps if regs[e.trial_id] is not None and e.trial_id in fitted]

        def solve(trials):
            best = (math.inf, 0.0, 0.0)
            for tau in TURN_LAGS_S:
                g, sse = self._gain_and_sse(
                    [regs[e.trial_id][tau] for e in trials],
                    [base.insample_residuals_[e.trial_id] for e in trials])
                if sse < best[0]:
                    best = (sse, g, tau)
            return best[1], best[2]

        self.gain_, self.lag_s_ = solve(train) if train else (0.0, 0.0)
        self.insample_residuals_, self.heldout_residuals_, self.amplitude_ = {}, {}, {}
        for e in exps:
            tid = e.trial_id
            r_in, r_ho = base.insample_residuals_[tid], base.heldout_residuals_[tid]
            if regs[tid] is None:  # no measured heading: nothing to predict with
                self.insample_residuals_[tid] = dict(r_in)
                self.heldout_residuals_[tid] = dict(r_ho)
                self.amplitude_[tid] = dict.fromkeys(SIGNALS, 0.0)
                continue
            a = regs[tid][self.lag_s_]
            others = [o for o in train if o.trial_id != tid]
            g_o, tau_o = (solve(others) if tid in fitted and others
                          else (self.gain_, self.lag_s_))
            a_o = regs[tid][tau_o]
            self.insample_residuals_[tid] = {s: r_in[s] - self.gain_ * a[s] for s in SIGNALS}
            self.heldout_residuals_[tid] = {s: r_ho[s] - g_o * a_o[s] for s in SIGNALS}
            self.amplitude_[tid] = {s: float(np.sqrt(np.mean((self.gain_ * a[s]) ** 2)))
                                    for s in SIGNALS}
        self.n_params_ = base.n_params_ + 1 + int(self.fit_gain)
        self.coefficients_ = base.coefficients_
        self.size_ = None
        return self

    def predict(self, experiment: Experiment) -> dict[str, np.ndarray]:
        """Null prediction plus the velocity change of the measured turn."""
        sim = dict(self.base.predict(experiment))
        a = turn_regressor(experiment, sim, self.lag_s_)
        if a is not None:
            for s in SIGNALS:
                sim[s] = sim[s] + self.gain_ * a[s]
        return sim


# ----------------------------------------------------------------------------- catch-all
HARMONICS = (1, 2, 3)
TURN_FEATURE_LAGS_S = (0.0, 0.4)
#: names of the columns of :func:`catchall_features` (u: cycle-averaged model speed /
#: 0.3 m/s; f, xi, Ks normalised; x, y: tank position in -1..1; turn: the measured
#: turn's velocity change, :func:`turn_regressor`)
CATCHALL_FEATURE_NAMES = (
    "1", "u", "u^2", "u^3", "du/dt", "vx_model", "vy_model", "exp(-t)", "t exp(-t)",
    *[f"{fn}({k}phi){'' if m == '1' else ' ' + m}" for k in HARMONICS
      for m in ("1", "u", "f", "xi", "Ks") for fn in ("cos", "sin")],
    *[f"{pos}{v}" for pos in ("x", "y", "x^2", "y^2", "xy") for v in ("", " vx", " vy")],
    *[f"turn_{c}(lag {tau:g} s)" for tau in TURN_FEATURE_LAGS_S for c in ("vx", "vy")],
)


def catchall_features(exp: Experiment, sim: dict[str, np.ndarray]) -> np.ndarray:
    """Regressors of the flexible candidate for one trial (N, F).

    Built from the null model's own outputs (speed, transient), the drive (tail-beat
    phase, f, xi, Ks) and the measured track (tank position): what the named effects
    act through, without their physics.
    """
    t = exp.t - exp.t[0]
    f = exp.tail_beat_frequency
    ph = 2 * np.pi * f * t
    vx, vy = sim["vx"], sim["vy"]
    speed = np.hypot(vx, vy)
    # cycle-averaged speed: the slow part that drag/thrust effects change
    # (at most the trial's length: convolve(mode="same") returns the longer of the two,
    # so a short trial or a wrongly low f would otherwise change the feature's length)
    n = min(max(1, int(round(1.0 / (f * exp.dt)))), speed.size)
    u = np.convolve(np.nan_to_num(speed), np.ones(n) / n, mode="same")
    u_n = u / 0.3
    du = np.gradient(u, exp.t)
    L, W = exp.extra.get("tank_size_m", (5.0, 4.0))
    xn = 2 * exp.outputs["x0"] / L - 1
    yn = 2 * exp.outputs["y0"] / W - 1
    f_n = (f - 1.8) / 0.4
    xi_n = (exp.xi_deg - 40.0) / 30.0
    ks_n = 0.0 if exp.ks_gmm_per_deg is None else exp.ks_gmm_per_deg / 100.0
    cols = [np.ones_like(t), u_n, u_n**2, u_n**3, du, vx / 0.3, vy / 0.3,
            np.exp(-t / 1.0), t * np.exp(-t / 1.0)]
    for k in HARMONICS:
        c, s = np.cos(k * ph), np.sin(k * ph)
        for m in (1.0, u_n, f_n, xi_n, ks_n):
            cols += [c * m, s * m]
    for pos in (xn, yn, xn * xn, yn * yn, xn * yn):
        cols += [pos, pos * vx / 0.3, pos * vy / 0.3]
    # a turn seen in the measured heading (slow, whatever turned the robot), at two lags
    turns = _turn_regressors(exp, sim, TURN_FEATURE_LAGS_S)
    for tau in TURN_FEATURE_LAGS_S:
        a = turns[tau] if turns is not None else {"vx": np.zeros_like(t), "vy": np.zeros_like(t)}
        cols += [a["vx"], a["vy"]]
    X = np.stack([np.broadcast_to(np.asarray(c, float), t.shape) for c in cols], axis=1)
    return np.nan_to_num(X)


#: forward selection of the catch-all's features stops when the best further feature
#: lowers the leave-one-trial-out SSE by less than this fraction (or after
#: :data:`MAX_FEATURES`).  A pooled ridge over all ~60 features (penalty by
#: leave-one-trial-out) added estimation noise to every trial: 2-4 % above the null's
#: held-out MSE on trials at the noise floor, which made a catch-all that closed 40 %
#: of a wave's gap inconsistent over trials.  Sparse, as the issue suggests.
SELECTION_MIN_GAIN = 0.005
#: ... and when the per-trial relative gains are not consistent (mean > this many
#: standard errors; 1 = the one-standard-error rule of cross-validation)
SELECTION_T = 1.0
MAX_FEATURES = 12
#: relative ridge of the selected features' normal equations (numerical safety only)
SELECTION_RIDGE = 1e-8


def _solve_subset(A: np.ndarray, b: np.ndarray, S: list[int]) -> np.ndarray:
    M = A[np.ix_(S, S)]
    return np.linalg.solve(M + SELECTION_RIDGE * np.diag(np.diag(M) + 1e-300), b[S])


def forward_select(Xs: list[np.ndarray], ys: list[np.ndarray], yh: list[np.ndarray]
                   ) -> list[int]:
    """Columns chosen greedily by leave-one-trial-out prediction error.

    ``Xs``: each training trial's features; ``ys``: its in-sample target (what a fit
    learns from); ``yh``: its held-out target (what the left-out trial is scored on).
    All from per-trial Gram matrices, so each step costs a few small solves.
    """
    K = len(Xs)
    if K < 2:
        return []
    A = [X.T @ X for X in Xs]
    b = [X.T @ y for X, y in zip(Xs, ys, strict=True)]
    c = [X.T @ y for X, y in zip(Xs, yh, strict=True)]
    yy = [float(y @ y) for y in yh]
    A_all, b_all = sum(A), sum(b)

    def loto(S: list[int]) -> np.ndarray:
        sse = np.array(yy, float)
        if not S:
            return sse
        for k in range(K):
            beta = _solve_subset(A_all - A[k], b_all - b[k], S)
            sse[k] += -2 * float(beta @ c[k][S]) + float(beta @ A[k][np.ix_(S, S)] @ beta)
        return sse

    def accepted(new: np.ndarray, old: np.ndarray) -> bool:
        # pooled gain, and the per-trial relative gains consistent (one-standard-error
        # rule: their mean at least SELECTION_T standard errors above 0) -- with 3-4
        # trials a feature that fits one trial's tracking error lowers the pooled sum
        # while the other folds get worse
        if not new.sum() < old.sum() * (1.0 - SELECTION_MIN_GAIN):
            return False
        d = 1.0 - new / np.maximum(old, 1e-300)
        se = d.std(ddof=1) / math.sqrt(d.size)
        return bool(d.mean() > SELECTION_T * se)

    chosen: list[int] = []
    current = loto(chosen)
    usable = [j for j in range(A_all.shape[0]) if A_all[j, j] > 0]
    while len(chosen) < MAX_FEATURES:
        trials = sorted(((loto([*chosen, j]), j) for j in usable if j not in chosen),
                        key=lambda x: x[0].sum())
        pick = next(((sse, j) for sse, j in trials if accepted(sse, current)), None)
        if pick is None:
            break
        current, j = pick
        chosen.append(j)
    return chosen


def harmonic_basis(exp: Experiment, sim: dict[str, np.ndarray]) -> np.ndarray:
    """Per-trial flexible terms: tail-beat harmonics 1..3 x (1, speed) and a quadratic
    trend in time (start-up and slow drifts)."""
    t = exp.t - exp.t[0]
    T = max(float(t[-1]), 1.0)
    ph = 2 * np.pi * exp.tail_beat_frequency * t
    u = np.hypot(np.nan_to_num(sim["vx"]), np.nan_to_num(sim["vy"])) / 0.3
    cols = [np.ones_like(t), t / T, (t / T) ** 2]
    for k in (1, 2, 3):
        for m in (1.0, u):
            cols += [np.cos(k * ph) * m, np.sin(k * ph) * m]
    return np.stack([np.broadcast_to(np.asarray(c, float), t.shape) for c in cols], axis=1)


#: relative ridge penalties tried for the per-trial harmonic terms of the catch-all,
#: chosen by their in-trial cross-validated error pooled over the training trials: at
#: the smallest, the 15 terms of a 10 s trial add ~10 % of the noise variance to its
#: held-out residual where the trial has nothing at the harmonics
HARMONIC_PENALTIES = (1e-2, 1e-1, 1.0, 10.0, 100.0)


def harmonic_fit(exp: Experiment, r: np.ndarray, sim: dict[str, np.ndarray], *,
                 penalty: float = BAND_RIDGE) -> tuple[np.ndarray, np.ndarray, int]:
    """In-sample fit, in-trial CV prediction and parameter count of the harmonic terms.

    CV folds alternate whole tail-beat cycles: the fold pattern's period (two cycles,
    f/2) is not in the harmonic basis, so it cannot alias into it.  ``penalty`` is the
    ridge penalty relative to the mean eigenvalue of the normal matrix.
    """
    X = harmonic_basis(exp, sim)
    ok = np.isfinite(r)
    fit_in = np.zeros_like(r)
    cv = np.zeros_like(r)
    if ok.sum() < 3 * X.shape[1]:
        return fit_in, cv, 0
    fit_in[ok] = X[ok] @ _ridge(X[ok], r[ok], penalty)
    cyc = np.floor((exp.t - exp.t[0]) * exp.tail_beat_frequency).astype(int) % 2
    for b in (0, 1):
        tr, te = ok & (cyc != b), cyc == b
        cv[te] = X[te] @ _ridge(X[tr], r[tr], penalty)
    return fit_in, cv, X.shape[1]


class CatchAllCandidate(_Candidate):
    """Flexible residual model: sparse pooled regression on phase/speed/position/turn
    features, plus per-trial tail-beat harmonics.

    The regression's features (:data:`CATCHALL_FEATURE_NAMES`) are chosen by forward
    selection on leave-one-trial-out prediction (:func:`forward_select`) over the
    trials the null was fitted on; held out, a trial is predicted by the regression
    fitted without it (the others: with all of them).  The per-trial harmonic terms
    (:func:`harmonic_fit`) take what differs from trial to trial at the tail-beat
    harmonics (a resonance of the passive joint near one omega); held out, they are
    cross-validated over alternating cycles, which pure noise does not survive.  No
    free per-trial band terms: they would interpolate the measurement noise's own low
    frequencies and must be charged for it (the charge swamped moderate effects).

    Parameters
    ----------
    base : a fitted null :class:`PhysicsCandidate`

    Attributes
    ----------
    coef_ : signal -> regression coefficients over all features (0 where not chosen)
    features_ : signal -> names of the chosen features, in the order chosen
    harmonic_penalty_ : signal -> chosen relative penalty of the per-trial harmonics
    insample_residuals_, heldout_residuals_, n_params_
    regression_residuals_ : trial id -> {signal: residual after the pooled regression,
        before the per-trial harmonics}
    """

    name = "catch_all"

    def __init__(self, base: PhysicsCandidate) -> None:
        self.base = base

    def fit(self, experiments: Sequence[Experiment]) -> CatchAllCandidate:
        exps = list(experiments)
        base = self.base
        feats = {e.trial_id: catchall_features(e, base.predictions_[e.trial_id])
                 for e in exps}
        self.coef_, self.features_, self.harmonic_penalty_ = {}, {}, {}
        self.regression_residuals_: dict[str, dict[str, np.ndarray]] = {}
        self.insample_residuals_ = {e.trial_id: {} for e in exps}
        self.heldout_residuals_ = {e.trial_id: {} for e in exps}
        n_par = base.n_params_
        # the regression learns only from the trials the base was fitted on; the others (see
        # PhysicsCandidate.evaluate_heldout) are held out from it as well
        fitted = set(getattr(base, "trial_ids_", None) or [e.trial_id for e in exps])
        train = [e for e in exps if e.trial_id in fitted]
        train_index = {e.trial_id: k for k, e in enumerate(train)}

        def finite(e, res, s):
            y = res[e.trial_id][s]
            m = np.isfinite(y)
            return feats[e.trial_id][m], y[m]

        for s in SIGNALS:
            ins = [finite(e, base.insample_residuals_, s) for e in train]
            hos = [finite(e, base.heldout_residuals_, s) for e in train]
            S = forward_select([a for a, _ in ins], [b for _, b in ins], [b for _, b in hos])
            A = sum(a.T @ a for a, _ in ins)
            bb = sum(a.T @ y for a, y in ins)
            beta = np.zeros(len(CATCHALL_FEATURE_NAMES))
            if S:
                beta[S] = _solve_subset(A, bb, S)
            self.coef_[s], self.features_[s] = beta, [CATCHALL_FEATURE_NAMES[j] for j in S]
            n_par += len(S)
            r_reg = {e.trial_id: base.insample_residuals_[e.trial_id][s]
                     - feats[e.trial_id] @ beta for e in exps}

            def harmonic_cv_sse(pen, r_reg=r_reg):
                sse = 0.0
                for e in train:
                    r = r_reg[e.trial_id]
                    _, cv, _ = harmonic_fit(e, r, base.predictions_[e.trial_id], penalty=pen)
                    d = (r - cv)[np.isfinite(r)]
                    sse += float(d @ d)
                return sse

            pen_h = min(HARMONIC_PENALTIES, key=harmonic_cv_sse)
            self.harmonic_penalty_[s] = pen_h
            for e in exps:
                tid = e.trial_id
                F = feats[tid]
                sim = base.predictions_[tid]
                r_in = r_reg[tid]
                self.regression_residuals_.setdefault(tid, {})[s] = r_in
                h_in, _, nh = harmonic_fit(e, r_in, sim, penalty=pen_h)
                self.insample_residuals_[tid][s] = r_in - h_in
                b_o = beta
                if tid in fitted:
                    n_par += nh
                    k = train_index[tid]
                    if S and len(train) > 1:
                        a_k, y_k = ins[k]
                        b_o = np.zeros_like(beta)
                        b_o[S] = _solve_subset(A - a_k.T @ a_k, bb - a_k.T @ y_k, S)
                r_ho = base.heldout_residuals_[tid][s] - F @ b_o
                _, cv_h, _ = harmonic_fit(e, r_ho, sim, penalty=pen_h)
                self.heldout_residuals_[tid][s] = r_ho - cv_h
        self.n_params_ = n_par
        self.coefficients_ = base.coefficients_
        self.size_ = None
        return self

    def predict(self, experiment: Experiment) -> dict[str, np.ndarray]:
        """Null prediction plus the pooled regression (the per-trial harmonics need the
        trial's own residual and are not part of a prediction)."""
        sim = dict(self.base.predict(experiment))
        X = catchall_features(experiment, sim)
        for s in SIGNALS:
            sim[s] = sim[s] + X @ self.coef_[s]
        return sim


def describe(candidate: Any) -> dict[str, Any]:
    """JSON-able parameters of a fitted candidate."""
    out: dict[str, Any] = {}
    if isinstance(candidate, PhysicsCandidate):
        out["size"] = candidate.size_
        out["coefficients"] = candidate.coefficients_
        out["refit"] = list(candidate.refit)
        if candidate.effect is not None:
            from pipeline.model.effects import make_effect

            if candidate.effect == "camera_distortion":
                from pipeline.model.effects import CameraDistortion

                ref = CameraDistortion.reference
                out["physical"] = {k: candidate.size_ * v for k, v in ref.items()}
            else:
                out["physical"] = make_effect(candidate.effect, max(candidate.size_, 0.0)).values
        out["frequency_correction"] = candidate.frequency_correction_
        out["n_simulations"] = candidate.fit_.n_simulations
    elif isinstance(candidate, WaveCandidate):
        out["turn_gain"] = candidate.gain_
        out["turn_lag_s"] = candidate.lag_s_
        out["turn_rms"] = candidate.amplitude_
    elif isinstance(candidate, CatchAllCandidate):
        out["features"] = candidate.features_
        out["harmonic_penalty"] = candidate.harmonic_penalty_
    out["n_params"] = candidate.n_params_
    return out


__all__ = ["CatchAllCandidate", "PhysicsCandidate", "WaveCandidate", "DEFAULT_FREQ_REL_STD",
           "catchall_features", "describe", "heading_deviation", "turn_regressor",
           "wall_distance"]
