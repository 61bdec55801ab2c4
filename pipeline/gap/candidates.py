"""The candidate library of the gap diagnosis (scikit-learn style estimators).

Every candidate explains the measured Vx, Vy of a set of trials; after ``fit`` it holds,
per trial, its in-sample residual (for the BIC) and its *held-out* residual (for the
ranking):

* :class:`PhysicsCandidate` -- the base model (``effect=None``: the null candidate) or
  the base model plus one contract effect from :mod:`pipeline.synth.effects`, its size
  fitted with the identifiable base coefficients and the per-trial frequency nuisance
  (:mod:`pipeline.gap.core`).  Held out: leave one trial (= one regime: build x xi)
  out, by the linearised refit :func:`pipeline.gap.core.loo_parameters`, then simulated.
* :class:`WaveCandidate` -- ``wave_disturbance``.  Wall waves have random phases: no
  deterministic refit can predict them on another trial.  The candidate is therefore a
  *disturbance model*: per trial, band-limited (0.3-1.3 Hz, below every tail-beat
  frequency of the robot, 1.4-2.2 Hz) sinusoids times the wall-proximity gain
  1 + 2 exp(-d / 0.6 m), fitted as nuisance parameters by linear least squares on the
  null model's residual (the band terms are nearly orthogonal to what the base
  coefficients change -- the mean and the tail-beat harmonics -- so fitting them after
  the null refit equals a joint fit).  Held out: within each trial, interleaved 0.4 s
  blocks (0.15 s), each predicted from a fit to the others, so pure noise is *not*
  "explained" (the smooth band fit cannot interpolate noise decorrelated within
  ~0.1 s) while a wave of period >= 0.77 s is.  Its parameter count enters the BIC in full.
* :class:`CatchAllCandidate` -- the flexible alternative: ridge regression, pooled over
  trials, of the null residual on tail-beat-phase harmonics x (1, speed, f, xi, Ks),
  speed polynomials and the start-up transient, tank position and position x velocity
  terms; then the per-trial band terms of :class:`WaveCandidate`.  Held out: the ridge
  trained on the other trials.  When it closes much more of the gap than any named
  effect the gap is real but "unknown".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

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
#: the disturbance band (Hz) and the wall-proximity length scale (m) of the wave model
BAND_HZ = (0.3, 1.3)
WALL_LENGTH_M = 0.6
#: in-trial cross-validation block length (s): > the noise correlation time (~0.08 s)
CV_BLOCK_S = 0.15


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


def band_basis(exp: Experiment, band: tuple[float, float] = BAND_HZ) -> np.ndarray:
    """(N, 2J) cos/sin at 1/T-spaced frequencies in ``band``, times the wall gain."""
    t = exp.t - exp.t[0]
    T = max(float(t[-1]), 1.0)
    freqs = np.arange(band[0], band[1] + 1e-9, 1.0 / T)
    gain = 1.0 + 2.0 * np.exp(-wall_distance(exp) / WALL_LENGTH_M)
    cols = []
    for f in freqs:
        cols += [np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t)]
    return np.stack(cols, axis=1) * gain[:, None]


def _ridge(X: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    m = np.isfinite(y) & np.all(np.isfinite(X), axis=1)
    X, y = X[m], y[m]
    A = X.T @ X
    return np.linalg.solve(A + lam * np.trace(A) / max(A.shape[0], 1) * np.eye(A.shape[0]),
                           X.T @ y)


#: relative ridge of the per-trial band fit: keeps the 2J x 2J normal matrix of a short
#: trial well conditioned without shrinking a real wave noticeably
BAND_RIDGE = 1e-2


def noise_band_fraction(rho: float, band: tuple[float, float] = BAND_HZ,
                        dt: float = 1.0 / 30.0) -> float:
    """Fraction of an AR(1) noise's variance (lag-1 correlation ``rho``) in ``band``.

    The band terms interpolate whatever of the *noise* lies in the band as well as a
    real wave: that part is predictable within a trial and no evidence of waves.  The
    diagnosis charges the band models this expected share of the noise floor.
    """
    w = np.linspace(0.0, np.pi, 4001)
    S = (1 - rho**2) / (1 - 2 * rho * np.cos(w) + rho**2)
    f = w / (2 * np.pi * dt)
    m = (f >= band[0]) & (f <= band[1])
    return float(np.trapezoid(S * m, w) / np.trapezoid(S, w))


def band_fit(exp: Experiment, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """In-sample fit, in-trial cross-validated prediction and parameter count of the band
    terms for residual ``r`` of trial ``exp``."""
    X = band_basis(exp)
    ok = np.isfinite(r)
    fit_in = np.full(r.shape, np.nan)
    cv = np.full(r.shape, np.nan)
    if ok.sum() < 2 * X.shape[1]:
        return np.zeros_like(r), np.zeros_like(r), 0
    fit_in[ok] = X[ok] @ _ridge(X[ok], r[ok], BAND_RIDGE)
    # two folds of alternating short blocks: every gap is short against the band's
    # shortest period (0.77 s), so the prediction is an interpolation, and the
    # alternation (period 2 x 0.15 s = 3.3 Hz) is far above the band, so it cannot alias
    # into it; long or random blocks leave gaps the band basis extrapolates wildly.
    block = np.floor((exp.t - exp.t[0]) / CV_BLOCK_S).astype(int) % 2
    for b in (0, 1):
        tr = ok & (block != b)
        te = block == b
        cv[te] = X[te] @ _ridge(X[tr], r[tr], BAND_RIDGE)
    return np.nan_to_num(fit_in), np.nan_to_num(cv), X.shape[1]


class WaveCandidate(_Candidate):
    """``wave_disturbance`` as a per-trial band-limited disturbance on the null model.

    Parameters
    ----------
    base : a fitted null :class:`PhysicsCandidate`

    Attributes
    ----------
    insample_residuals_, heldout_residuals_ : trial id -> {signal: residual}
    n_params_ : the base's plus every band coefficient of every trial and signal
    amplitude_ : trial id -> RMS of the fitted band response per signal (m/s)
    """

    name = "wave_disturbance"

    def __init__(self, base: PhysicsCandidate) -> None:
        self.base = base

    def fit(self, experiments: Sequence[Experiment]) -> WaveCandidate:
        self.insample_residuals_, self.heldout_residuals_ = {}, {}
        self.amplitude_ = {}
        n_band = 0
        # parameters the BIC charges: the band terms of the trials the base was fitted on
        # (the BIC compares in-sample fits on those trials)
        fitted = set(getattr(self.base, "trial_ids_", None)
                     or [e.trial_id for e in experiments])
        for e in experiments:
            tid = e.trial_id
            ins, ho, amp = {}, {}, {}
            for s in SIGNALS:
                r_in = self.base.insample_residuals_[tid][s]
                r_ho = self.base.heldout_residuals_[tid][s]
                f_in, _, k = band_fit(e, r_in)
                _, cv_ho, _ = band_fit(e, r_ho)
                ins[s] = r_in - f_in
                ho[s] = r_ho - cv_ho
                amp[s] = float(np.sqrt(np.mean(f_in**2)))
                n_band += k if tid in fitted else 0
            self.insample_residuals_[tid] = ins
            self.heldout_residuals_[tid] = ho
            self.amplitude_[tid] = amp
        self.n_params_ = self.base.n_params_ + n_band
        self.coefficients_ = self.base.coefficients_
        self.size_ = None
        return self

    def predict(self, experiment: Experiment) -> dict[str, np.ndarray]:
        """Null prediction plus the band response fitted to this trial's residual."""
        sim = dict(self.base.predict(experiment))
        for s in SIGNALS:
            r = experiment.outputs[s] - sim[s]
            f_in, _, _ = band_fit(experiment, r)
            sim[s] = sim[s] + f_in
        return sim


# ----------------------------------------------------------------------------- catch-all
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
    for k in (1, 2, 3):
        c, s = np.cos(k * ph), np.sin(k * ph)
        for m in (1.0, u_n, f_n, xi_n, ks_n):
            cols += [c * m, s * m]
    for pos in (xn, yn, xn * xn, yn * yn, xn * yn):
        cols += [pos, pos * vx / 0.3, pos * vy / 0.3]
    X = np.stack([np.broadcast_to(np.asarray(c, float), t.shape) for c in cols], axis=1)
    return np.nan_to_num(X)


#: ridge penalties tried (relative to the mean eigenvalue); chosen by GCV on the training data
RIDGE_GRID = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)


def _ridge_gcv(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Ridge coefficients, penalty and effective degrees of freedom by GCV."""
    m = np.isfinite(y)
    X, y = X[m], y[m]
    U, s, Vt = np.linalg.svd(X, full_matrices=False)
    uy = U.T @ y
    scale = np.mean(s**2)
    best = None
    for lam in RIDGE_GRID:
        d = s**2 / (s**2 + lam * scale)
        dof = float(d.sum())
        resid = y - U @ (d * uy)
        gcv = float(resid @ resid) / max(y.size * (1 - dof / y.size) ** 2, 1e-300)
        if best is None or gcv < best[0]:
            best = (gcv, lam, dof, Vt.T @ (d / np.where(s > 0, s, 1.0) * uy))
    return best[3], best[1], best[2]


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


def harmonic_fit(exp: Experiment, r: np.ndarray, sim: dict[str, np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """In-sample fit, in-trial CV prediction and parameter count of the harmonic terms.

    CV folds alternate whole tail-beat cycles: the fold pattern's period (two cycles,
    f/2) is not in the harmonic basis, so it cannot alias into it.
    """
    X = harmonic_basis(exp, sim)
    ok = np.isfinite(r)
    fit_in = np.zeros_like(r)
    cv = np.zeros_like(r)
    if ok.sum() < 3 * X.shape[1]:
        return fit_in, cv, 0
    fit_in[ok] = X[ok] @ _ridge(X[ok], r[ok], BAND_RIDGE)
    cyc = np.floor((exp.t - exp.t[0]) * exp.tail_beat_frequency).astype(int) % 2
    for b in (0, 1):
        tr, te = ok & (cyc != b), cyc == b
        cv[te] = X[te] @ _ridge(X[tr], r[tr], BAND_RIDGE)
    return fit_in, cv, X.shape[1]


class CatchAllCandidate(_Candidate):
    """Flexible residual model: pooled ridge on phase/speed/position features + band terms.

    Parameters
    ----------
    base : a fitted null :class:`PhysicsCandidate`

    Attributes
    ----------
    coef_ : signal -> ridge coefficients (all trials)
    dof_ : signal -> effective degrees of freedom of the ridge
    insample_residuals_, heldout_residuals_, n_params_
    """

    name = "catch_all"

    def __init__(self, base: PhysicsCandidate) -> None:
        self.base = base

    def fit(self, experiments: Sequence[Experiment]) -> CatchAllCandidate:
        exps = list(experiments)
        feats = {e.trial_id: catchall_features(e, self.base.predictions_[e.trial_id])
                 for e in exps}
        self.coef_, self.dof_ = {}, {}
        self.ridge_residuals_: dict[str, dict[str, np.ndarray]] = {}
        self.insample_residuals_ = {e.trial_id: {} for e in exps}
        self.heldout_residuals_ = {e.trial_id: {} for e in exps}
        n_par = self.base.n_params_
        # the ridge learns only from the trials the base was fitted on; the others (see
        # PhysicsCandidate.evaluate_heldout) are held out from it as well
        fitted = set(getattr(self.base, "trial_ids_", None) or [e.trial_id for e in exps])
        train = [e for e in exps if e.trial_id in fitted]
        for s in SIGNALS:
            X = np.concatenate([feats[e.trial_id] for e in train])
            y = np.concatenate([self.base.insample_residuals_[e.trial_id][s] for e in train])
            beta, _, dof = _ridge_gcv(X, y)
            self.coef_[s], self.dof_[s] = beta, dof
            n_par += dof
            for e in exps:
                tid = e.trial_id
                r_in = self.base.insample_residuals_[tid][s] - feats[tid] @ beta
                self.ridge_residuals_.setdefault(tid, {})[s] = r_in
                sim = self.base.predictions_[tid]
                h_in, _, nh = harmonic_fit(e, r_in, sim)
                f_in, _, nb = band_fit(e, r_in - h_in)
                self.insample_residuals_[tid][s] = r_in - h_in - f_in
                if tid in fitted:
                    n_par += nb + nh
                # held out: ridge trained on the other (fitted) trials, applied to this one
                others = [o for o in train if o.trial_id != tid]
                if tid not in fitted:
                    b_o = beta
                elif others:
                    Xo = np.concatenate([feats[o.trial_id] for o in others])
                    yo = np.concatenate([self.base.insample_residuals_[o.trial_id][s]
                                         for o in others])
                    b_o, _, _ = _ridge_gcv(Xo, yo)
                else:
                    b_o = beta
                r_ho = self.base.heldout_residuals_[tid][s] - feats[tid] @ b_o
                _, cv_h, _ = harmonic_fit(e, r_ho, sim)
                _, cv, _ = band_fit(e, r_ho - cv_h)
                self.heldout_residuals_[tid][s] = r_ho - cv_h - cv
        self.n_params_ = n_par
        self.coefficients_ = self.base.coefficients_
        self.size_ = None
        return self

    def predict(self, experiment: Experiment) -> dict[str, np.ndarray]:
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
            from pipeline.synth.effects import make_effect

            if candidate.effect == "camera_distortion":
                from pipeline.synth.effects import CameraDistortion

                ref = CameraDistortion.reference
                out["physical"] = {k: candidate.size_ * v for k, v in ref.items()}
            else:
                out["physical"] = make_effect(candidate.effect, max(candidate.size_, 0.0)).values
        out["frequency_correction"] = candidate.frequency_correction_
        out["n_simulations"] = candidate.fit_.n_simulations
    elif isinstance(candidate, WaveCandidate):
        out["band_hz"] = list(BAND_HZ)
        out["wall_length_m"] = WALL_LENGTH_M
        out["band_rms"] = candidate.amplitude_
    elif isinstance(candidate, CatchAllCandidate):
        out["ridge_dof"] = candidate.dof_
    out["n_params"] = candidate.n_params_
    return out


__all__ = ["CatchAllCandidate", "PhysicsCandidate", "WaveCandidate", "DEFAULT_FREQ_REL_STD",
           "band_fit", "catchall_features", "describe", "wall_distance"]
