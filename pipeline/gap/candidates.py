"""The effect candidates of the gap diagnosis: the base model refitted with one effect.

:class:`PhysicsCandidate` is the base model (``effect=None``: the null candidate) or the
base model plus one effect, its size fitted with the identifiable base coefficients and
the per-trial frequency and heading nuisances (:mod:`pipeline.gap.core`).  Held out:
leave one trial (= one regime: build x xi) out, by the linearised refit
:func:`pipeline.gap.core.loo_parameters`, then simulated.

Every effect of :data:`pipeline.model.effects.EFFECTS` is such a candidate, its metadata
(size bounds and scan, the size below which it is interpolated, when it applies) read
from the effect class.  A subclass registered under an effect's name (or a new name)
changes how the effect enters a simulation: override :meth:`PhysicsCandidate.extensions`
(model side: extensions of :mod:`pipeline.model.extensions`) and/or
:meth:`PhysicsCandidate.observe` (measurement side: the simulated outputs as the camera
would give them), e.g. :class:`pipeline.gap.camera.CameraCandidate`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.gap.core import (
    DEFAULT_SIZE_BOUNDS,
    SIGNALS,
    ModelSpec,
    PhysicsFit,
    diff_steps,
    fit_physics,
    heading_column,
    lag1,
    loo_parameters,
    residuals,
    simulate_candidate,
    weighted_residual,
)
from pipeline.gap.library import Candidate
from pipeline.gap.options import GapOptions
from pipeline.identification.experiment import Experiment
from pipeline.model.effects import DEFAULT_SIZE_SCAN, EFFECTS, Effect, make_effect
from pipeline.model.extensions import ModelExtension
from pipeline.model.params import FishParams


class PhysicsCandidate(Candidate):
    """Base model (+ one effect) refitted on trials.

    Parameters
    ----------
    effect : effect name, or None for the null candidate
    refit : base coefficients fitted (with the effect's size)
    coefficients : all eight base coefficients (start values; the others stay fixed)
    bounds : name -> (lower, upper) of the refitted coefficients
    size_start : start of the effect's size (None: the best of a coarse scan)
    freq_rel_std : per-trial prior std of the relative frequency correction
    delta_start : per-trial start of the frequency correction (e.g. the null fit's)
    max_nfev : iteration cap of the fit
    params : the model's fixed physical parameters
    options : the diagnosis's options (nuisance priors, fit settings)

    Class attributes (a subclass may set them; None: the model effect's metadata)
    ----------------
    size_bounds, size_scan, min_simulated_size : see :class:`pipeline.model.effects.Effect`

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
        options: GapOptions | None = None,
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
        self.options = options or GapOptions()

    stage = "effect"
    deterministic = True
    size_bounds: ClassVar[tuple[float, float] | None] = None
    size_scan: ClassVar[tuple[float, ...] | None] = None
    min_simulated_size: ClassVar[float | None] = None

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.effect or "null"

    # ------------------------------------------------------------------ plugin hooks
    @classmethod
    def effect_class(cls, effect: str) -> type[Effect] | None:
        """The model's class of ``effect`` (None for a candidate of the gap's own)."""
        return EFFECTS.get(effect)

    @classmethod
    def metadata(cls, effect: str, key: str, default: Any) -> Any:
        """``key`` of the candidate class, else of the model effect, else ``default``."""
        v = getattr(cls, key, None)
        if v is None:
            v = getattr(cls.effect_class(effect), key, None)
        return default if v is None else v

    @classmethod
    def interpolate_below(cls, effect: str) -> float:
        """Sizes in (0, this) are interpolated from 0 and this (``min_simulated_size``)."""
        return float(cls.metadata(effect, "min_simulated_size", 0.0))

    @classmethod
    def has_observe(cls) -> bool:
        """Whether the class has a measurement-side hook of its own (overrides
        :meth:`observe`)."""
        return cls.observe.__func__ is not PhysicsCandidate.observe.__func__

    @classmethod
    def acts_on_dynamics(cls, effect: str) -> bool:
        """Whether ``effect`` changes the dynamics: a registered model-side effect,
        simulated through the model's hooks (this class has no :meth:`observe` of its
        own)."""
        eff = cls.effect_class(effect)
        return eff is not None and eff.side == "model" and not cls.has_observe()

    @classmethod
    def applicable(cls, name: str, experiments: Sequence[Experiment]) -> str | None:
        """The model effect's verdict on each trial's sidecar calibration.

        A measurement-side effect is not simulated by the model's hooks: without a
        candidate class of its own (one that overrides :meth:`observe`) it is untestable.
        """
        eff = cls.effect_class(name)
        if eff is not None and eff.side == "measurement" and not cls.has_observe():
            return (f"{name} is measurement-side: it needs a registered candidate with an "
                    "observe hook (see pipeline.gap.camera)")
        for e in experiments if eff is not None else ():
            why = eff.applicable(e.extra.get("calibration") or {})
            if why:
                return why
        return None

    @classmethod
    def extensions(cls, exp: Experiment, effect: str, size: float) -> list[ModelExtension]:
        """Model extensions simulating ``effect`` at ``size`` on ``exp`` (model side)."""
        if cls.effect_class(effect) is None:
            return []
        eff = make_effect(effect, max(size, 0.0))
        if hasattr(eff, "tank_size"):
            eff.tank_size = tuple(exp.extra.get("tank_size_m", DEFAULT_TANK_SIZE_M))
        return [eff]

    @classmethod
    def observe(cls, exp: Experiment, out: dict[str, np.ndarray], effect: str,
                size: float) -> None:
        """Simulated outputs as the measurement would give them, in place (measurement side)."""

    def physical(self, size: float) -> dict[str, float]:
        """The effect's physical parameters at ``size`` (for ``diagnosis.json``)."""
        if self.effect_class(self.effect) is None:
            return {}
        return make_effect(self.effect, max(size, 0.0)).values

    # ------------------------------------------------------------------ fitting
    def _spec(self) -> ModelSpec:
        params = self.params or FishParams()
        coefs = dict(self.coefficients or params.hydro.values("identified"))
        if self.effect is None:
            return ModelSpec(None, self.refit, coefs, DEFAULT_SIZE_BOUNDS)
        bounds = tuple(self.metadata(self.effect, "size_bounds", DEFAULT_SIZE_BOUNDS))
        return ModelSpec(self.effect, self.refit, coefs, bounds, hooks=type(self))

    def _start_size(self, exps: Sequence[Experiment], spec: ModelSpec,
                    theta0: list[float]) -> float:
        # a coarse scan of the size (base coefficients and nuisances at their starts):
        # a few Gauss-Newton steps from 0.5 do not reach a large, nonlinear effect
        # (a servo lag of 4x is a phase lag of ~1 rad); 4 x K cheap simulations
        if self.size_start is not None:
            return float(self.size_start)
        grid = self.metadata(self.effect, "size_scan", DEFAULT_SIZE_SCAN)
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
                          freq_rel_std=self.freq_rel_std, nuisance=self.options.nuisance,
                          max_nfev=self.max_nfev, params=self.params)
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
            self.insample_residuals_[e.trial_id] = residuals(e, sim)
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
                theta, dk, hk = loo_parameters(fit, k, idx,
                                               damping=self.options.fit.loo_damping)
                sim, _ = simulate_candidate(e, spec, theta, dk, self.params, hk)
                self.heldout_residuals_[e.trial_id] = residuals(e, sim)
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
        spec, theta = self.spec_, self.fit_.theta
        nu = self.options.nuisance
        hs, nb = nu.heading_std_rad, nu.bound_stds
        exps = list(experiments)
        sds = (np.full(len(exps), nu.freq_rel_std) if freq_rel_std is None
               else np.asarray(freq_rel_std, float))
        for e, sd in zip(exps, sds, strict=True):
            sim0, _ = simulate_candidate(e, spec, theta, 0.0, self.params, 0.0)
            r0 = weighted_residual(e, sim0)
            lo = np.array([-nb * sd, -nb * hs])
            hi = -lo
            h = float(diff_steps(np.zeros(1), lo[:1], hi[:1])[0])
            sim1, _ = simulate_candidate(e, spec, theta, h, self.params, 0.0)
            J = np.stack([(weighted_residual(e, sim1) - r0) / h, heading_column(e, sim0)],
                         axis=1)
            # the priors as extra rows: (delta / sd, heading / heading_std)
            A = np.vstack([J, np.diag([1.0 / sd, 1.0 / hs])])
            b = np.concatenate([-r0, np.zeros(2)])
            x, *_ = np.linalg.lstsq(A, b, rcond=None)
            dk, hk = (float(v) for v in np.clip(x, lo, hi))
            sim, _ = simulate_candidate(e, spec, theta, dk, self.params, hk)
            res = residuals(e, sim)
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

    def identifiable_(self, rel_std: float | None = None
                      ) -> tuple[list[str], dict[str, float | None]]:
        """Refitted coefficients pinned to ``rel_std`` (autocorrelation-corrected local std).

        Same criterion as the identification stage's report: interior, and the local
        std inflated by sqrt((1 + rho1) / (1 - rho1)) at most ``rel_std`` of the value
        (default ``options.fit.identifiable_rel_std``).
        """
        rel_std = self.options.fit.identifiable_rel_std if rel_std is None else rel_std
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

    # ------------------------------------------------------------------ reporting
    def extra_params(self, null: Candidate) -> int:
        """One size, plus the coefficients it refits that the comparator does not
        (``fit.always_refit``); the null itself: none."""
        if self.effect is None:
            return 0
        return 1 + len(set(self.refit) - set(getattr(null, "refit", self.refit)))

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"size": self.size_, "coefficients": self.coefficients_,
                               "refit": list(self.refit)}
        if self.effect is not None:
            out["physical"] = self.physical(self.size_)
        out["frequency_correction"] = self.frequency_correction_
        out["n_simulations"] = self.fit_.n_simulations
        out["n_params"] = self.n_params_
        return out
