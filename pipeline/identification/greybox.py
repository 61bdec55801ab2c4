"""Grey-box identification of the hydrodynamic coefficients, as MATLAB's ``nlgreyest``.

:class:`GreyBoxIdentifier` (scikit-learn style) fits any subset of the eight table-4
coefficients (others fixed) to several experiments at once by output-error least
squares on Vx and Vy in the world frame (others selectable), each experiment simulated
with its own Ks, xi and measured tail-beat frequency:

    minimise  sum_k sum_i ((y_sim,k(t_i; theta) - y_meas,k(t_i)) / sigma_k,i)^2
    subject to lower <= theta <= upper,

with sigma the estimation stage's standard deviations (so measurement uncertainty
reaches the coefficients) and scipy's ``least_squares`` (method ``trf``).

Nuisances, start-up and prior (``FitOptions``)
----------------------------------------------
* ``initial_heading="estimated"``: a per-trial start-heading offset is fitted with the
  coefficients (``heading_offset[<id>]`` in ``coef_``, never in ``coefficients_``);
* ``startup="skip"`` (``"auto"``: on >= 3 trials): the first ``startup_cycles`` cycles of
  each trial count as zero rows (the simulation still starts from rest at t = 0);
* ``prior="table4"``: one row per free coefficient, (log c - log c_prior) / width, the
  width divided by the data's misfit scale (:meth:`GreyBoxIdentifier._scale_prior`).
The identification stage turns the first two on
(:class:`~pipeline.identification.options.StageFitOptions`); the estimator's
defaults are the paper's fit.

Numerics
--------
* The simulator integrates with fixed-step RK4, so the residual is a smooth,
  deterministic function of theta (no adaptive-step noise): forward differences with a
  relative step ``diff_step`` (1e-4 by default, far above the ~1e-12 round-off of the
  residual and small enough that the O(step) truncation stays < 1e-4 relative) give a
  Jacobian that is not integrator noise.  Integrator step and FD step are thus chosen
  together: the step of the former is fixed, the latter is sized against it.
* The Jacobian's columns are simulated in parallel across (parameter, experiment)
  pairs when ``n_jobs > 1``.
* Start values on or outside a bound are moved strictly inside (``least_squares``
  misbehaves with a start on a bound) and a message says so.
* Each simulation has a capped effort: the integrator stops on a non-finite state or
  a runaway speed; missing samples then get a large finite residual and a warning is
  logged, never a hang or a crash.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from pipeline.identification.experiment import Experiment
from pipeline.identification.options import FitOptions, ParallelOptions
from pipeline.model.params import HYDRO_NAMES, FishParams
from pipeline.model.simulate import SimulationOptions, TrialSetting, simulate
from pipeline.parallel import SerialExecutor, executor

log = logging.getLogger(__name__)

#: the fit explores coefficients outside table 4's bounds only within its own bounds
UNCHECKED = SimulationOptions(check_bounds=False)
#: residual (in measured-sigma units, per sample) standing in for a diverged simulation
DIVERGED_RESIDUAL_MPS = 1.0
#: ``FitOptions.startup="auto"`` leaves the start-up out of fits on at least this many
#: trials (docs/decisions/identification-trials.md)
STARTUP_SKIP_MIN_TRIALS = 3


# ----------------------------------------------------------------------------- simulation
def simulate_experiment(
    exp: Experiment,
    coefficients: dict[str, float],
    *,
    params: FishParams | None = None,
    extensions: Sequence[Any] = (),
) -> tuple[dict[str, np.ndarray], bool]:
    """Model outputs of ``exp`` on its time grid; returns (outputs, diverged)."""
    params = params or FishParams()
    dt = exp.dt
    setting = TrialSetting(
        joint=None,
        ks_gmm_per_deg=exp.ks_gmm_per_deg,
        tail_beat_frequency=exp.tail_beat_frequency,
        xi_deg=exp.xi_deg,
        duration=float(exp.t[-1]) + dt,  # one sample past the end: interp never runs out
        dt=dt,
        initial_pose=exp.initial_pose,
    )
    res = simulate(setting, params, coefficients=coefficients, extensions=extensions,
                   options=UNCHECKED)
    out = {}
    n_ok = res.t.size
    # theta0 (the head heading) is not fitted by the identification, but the gap stage
    # compares it with the measured heading (a disturbance turning the fish)
    sig = {"vx": res.vx, "vy": res.vy, "x0": res.x0, "y0": res.y0, "v": res.speed,
           "theta0": res.theta0}
    for name, y in sig.items():
        if n_ok >= 2:
            v = np.interp(exp.t, res.t, y, right=np.nan)
        else:
            v = np.full(exp.t.shape, np.nan)
        out[name] = v
    if extensions:  # measurement-side extensions act on the simulated track
        df = pd.DataFrame({"t": exp.t, "x0": out["x0"], "y0": out["y0"]})
        for ext in extensions:
            df = ext.observe(df)
        if not (df.x0.to_numpy() == out["x0"]).all():
            out["x0"], out["y0"] = df.x0.to_numpy(), df.y0.to_numpy()
            out["vx"] = np.gradient(out["x0"], exp.t)
            out["vy"] = np.gradient(out["y0"], exp.t)
            out["v"] = np.hypot(out["vx"], out["vy"])
    return out, bool(res.diverged)


def _turned(exp: Experiment, heading_offset: float) -> Experiment:
    """``exp`` with its start heading turned by ``heading_offset`` (rad); itself if 0."""
    if not heading_offset:
        return exp
    x, y, th = exp.initial_pose
    return dataclasses.replace(exp, initial_pose=(x, y, th + heading_offset))


def _residual_block(args) -> tuple[np.ndarray, bool]:
    exp, coefs, outputs, sigma_floor, params, extensions, heading_offset, skip_s = args
    exp = _turned(exp, heading_offset)
    sim, diverged = simulate_experiment(exp, coefs, params=params, extensions=extensions)
    # samples of the start-up left out (FitOptions.startup): zero rows keep the layout
    used = exp.t >= exp.t[0] + skip_s
    blocks = []
    for name in outputs:
        meas = exp.outputs[name]
        sigma = np.sqrt(exp.stds[name] ** 2 + sigma_floor**2)
        pred = sim[name]
        bad = ~np.isfinite(pred)
        if bad.any():
            pred = np.where(bad, meas + DIVERGED_RESIDUAL_MPS, pred)
        blocks.append(np.where(used, (pred - meas) / sigma, 0.0))
    return np.concatenate(blocks), diverged


# ----------------------------------------------------------------------------- estimator
@dataclass
class FitHistory:
    n_simulations: int = 0
    n_diverged: int = 0
    seconds: float = 0.0


class GreyBoxIdentifier:
    """Output-error grey-box estimator of the table-4 hydrodynamic coefficients.

    Parameters
    ----------
    options : FitOptions, optional
        the fit: free and fixed coefficients, start values, bounds, outputs, sigma
        floor, Jacobian step, iteration cap, random starts, start heading (the first
        heading is one noisy sample of the pose; an error of 0.5 deg turns a 0.3 m/s
        swim into a 2.6 mm/s Vy offset, which the drag coefficients would otherwise
        absorb: ``initial_heading="estimated"`` fits a per-trial offset, a nuisance in
        ``coef_`` as ``heading_offset[<id>]`` (rad), never in ``coefficients_``).
    parallel : ParallelOptions, optional
        where the simulations run.
    extensions : sequence
        model extensions active during the fit (gap candidates); their free
        parameters are fitted through ``extension_params``.
    extension_params : dict name -> (start, lower, upper, setter), optional
        extra free parameters; ``setter(extensions, value)`` applies one.
    params : FishParams, optional
        the model's fixed physical parameters and conventions.
    """

    def __init__(
        self,
        options: FitOptions | None = None,
        *,
        parallel: ParallelOptions | None = None,
        extensions: Sequence[Any] = (),
        extension_params: dict[str, tuple[float, float, float, Callable]] | None = None,
        params: FishParams | None = None,
    ) -> None:
        self.options = options or FitOptions()
        self.parallel = parallel or ParallelOptions()
        self.extensions = tuple(extensions)
        self.extension_params = extension_params
        self.params = params
        free, start = self.options.resolved()
        self.free = free
        self.start = start or None
        self.bounds = dict(self.options.bounds) or None
        self.outputs = tuple(self.options.outputs)

    # ---- set-up --------------------------------------------------------------------------
    def _setup(self, experiments: Sequence[Experiment] = ()) -> None:
        params = self.params or FishParams()
        table = params.hydro.coefficients
        unknown = [n for n in self.free if n not in HYDRO_NAMES]
        if unknown:
            raise ValueError(f"unknown coefficient(s) {unknown}; known: {list(HYDRO_NAMES)}")
        if self.options.initial_heading not in ("measured", "estimated"):
            raise ValueError(f"initial_heading must be 'measured' or 'estimated', got "
                             f"{self.options.initial_heading!r}")
        bad_out = [o for o in self.outputs if o not in ("vx", "vy", "x0", "y0", "v")]
        if bad_out:
            raise ValueError(f"unknown output(s) {bad_out}")
        start = {k: table[k].initial for k in HYDRO_NAMES}
        if self.start:
            extra = set(self.start) - set(HYDRO_NAMES)
            if extra:
                raise ValueError(f"unknown coefficient(s) in start: {sorted(extra)}")
            start.update({k: float(v) for k, v in self.start.items()})
        bounds = {k: (table[k].lower, table[k].upper) for k in HYDRO_NAMES}
        if self.bounds:
            bounds.update({k: (float(a), float(b)) for k, (a, b) in self.bounds.items()})
        self.messages_: list[str] = []
        for k, v in start.items():
            lo, hi = bounds[k]
            if not lo < hi:
                raise ValueError(f"bounds of {k}: lower {lo} must be < upper {hi}")
            if k not in self.free and not lo <= v <= hi:
                raise ValueError(f"fixed coefficient {k}={v} outside its bounds [{lo}, {hi}]")
        self._params = params
        self._fixed = dict(start)
        names = list(self.free)
        x0 = [start[k] for k in names]
        lo = [bounds[k][0] for k in names]
        hi = [bounds[k][1] for k in names]
        self._ext_names = list((self.extension_params or {}).keys())
        for name in self._ext_names:
            s, a, b, _ = self.extension_params[name]
            names.append(name)
            x0.append(s)
            lo.append(a)
            hi.append(b)
        # per-trial start-heading nuisances (one per distinct trial, shared by repeats)
        self._heading_index: dict[str, int] = {}
        if self.options.initial_heading == "estimated":
            for e in experiments:
                if e.trial_id not in self._heading_index:
                    self._heading_index[e.trial_id] = len(names)
                    names.append(heading_name(e.trial_id))
                    x0.append(0.0)
                    lo.append(-self.options.heading_bound_rad)
                    hi.append(self.options.heading_bound_rad)
        self.names_ = names
        self._lo = np.asarray(lo, float)
        self._hi = np.asarray(hi, float)
        self.start_ = np.asarray(x0, float)
        self.start_ = self._inside(self.start_, report=True)
        self.bounds_ = {n: (float(a), float(b)) for n, a, b in zip(names, lo, hi, strict=True)}
        self._prior = self._prior_terms(params)
        # "auto": the start-up is left out of a fit on several trials only (one trial
        # needs its start from rest to pin the drag against the added mass)
        n_trials = len({e.trial_id for e in experiments})
        mode = self.options.startup
        if mode == "auto":
            mode = "skip" if n_trials >= STARTUP_SKIP_MIN_TRIALS else "none"
        self.startup_mode_ = mode

    def _prior_terms(self, params: FishParams) -> list[tuple[int, float, float]]:
        """(column, centre, width) of each free coefficient with a prior (FitOptions.prior)."""
        opts = self.options
        if opts.prior == "none":
            if opts.prior_values:
                raise ValueError("prior_values given but prior='none'; set prior='table4'")
            return []
        centres = params.hydro.values("identified") | {k: float(v) for k, v in
                                                        opts.prior_values.items()}
        extra = set(centres) - set(HYDRO_NAMES)
        if extra:
            raise ValueError(f"unknown coefficient(s) in prior_values: {sorted(extra)}")
        bad = [k for k, v in centres.items() if not (math.isfinite(v) and v > 0)]
        if bad:
            raise ValueError(f"prior centre(s) {bad} must be > 0 (the prior is in log c)")
        return [(self.names_.index(n), centres[n], opts.prior_width)
                for n in self.free if n in self.names_]

    def _scale_prior(self, experiments: Sequence[Experiment]) -> None:
        """Weigh the prior against what the data really hold (``prior_scale="data"``).

        The data rows are in measurement-sigma units; under a model-form difference the
        misfit is many sigmas and strongly correlated, and eight prior rows would then
        weigh nothing against thousands of samples.  The prior rows are multiplied by
        sqrt(s2 (1 + rho) / (1 - rho)): s2 the mean squared data residual and rho its
        lag-1 autocorrelation at the prior centres -- the data's misfit variance and
        effective sample size, so the prior counts as the stated width would against
        data of that quality.
        """
        self.prior_scale_ = 1.0
        if not self._prior or self.options.prior_scale == "none":
            return
        from pipeline.identification.identifiability import autocorrelation

        x = self.start_.copy()
        for j, c, _ in self._prior:
            x[j] = c
        x = self._inside(x)
        r = np.concatenate([b for b, _ in self._map(self._tasks(x, experiments))])
        r = r[r != 0.0]
        if r.size < 3:
            return
        rho = min(max(float(autocorrelation(r, 1)[1]), 0.0), 0.999)
        self.prior_scale_ = float(math.sqrt(max(np.mean(r**2), 1.0) * (1 + rho) / (1 - rho)))
        self._prior = [(j, c, w / self.prior_scale_) for j, c, w in self._prior]
        self._cache = None

    def prior_summary(self) -> dict[str, Any] | None:
        """What ``params.json`` records of the prior (None when none was used)."""
        if not self._prior:
            return None
        return {"kind": self.options.prior, "width_log": self.options.prior_width,
                "centres": {self.names_[j]: c for j, c, _ in self._prior},
                "scale": self.options.prior_scale,
                "data_weight_factor": self.prior_scale_,
                "label": (f"Gaussian in log(coefficient), std {self.options.prior_width:g}, "
                          "centred on table 4"
                          + (" and the given values" if self.options.prior_values else ""))}

    def _inside(self, x: np.ndarray, *, report: bool = False) -> np.ndarray:
        # least_squares(trf) misbehaves with a start on a bound: move strictly inside
        x = np.array(x, float)
        margin = 1e-3 * (self._hi - self._lo)
        for i, name in enumerate(self.names_):
            lo, hi = self._lo[i] + margin[i], self._hi[i] - margin[i]
            if not lo <= x[i] <= hi:
                new = min(max(x[i], lo), hi)
                if report:
                    msg = (f"start value of {name}={x[i]:.6g} on/outside its bounds "
                           f"[{self._lo[i]:.6g}, {self._hi[i]:.6g}]; moved to {new:.6g}")
                    self.messages_.append(msg)
                    log.info(msg)
                x[i] = new
        return x

    def _coefficients(self, x: np.ndarray) -> tuple[dict[str, float], tuple]:
        coefs = dict(self._fixed)
        for name, v in zip(self.names_, x, strict=True):
            if name in coefs:
                coefs[name] = float(v)
        exts = self.extensions
        if self._ext_names:
            import copy

            exts = tuple(copy.deepcopy(e) for e in self.extensions)
            for name in self._ext_names:
                self.extension_params[name][3](exts, float(x[self.names_.index(name)]))
        return coefs, exts

    # ---- evaluation ---------------------------------------------------------------------
    def _map(self, tasks: list) -> list:
        self.history_.n_simulations += len(tasks)
        if self._pool is not None and len(tasks) > 1:
            out = self._pool.map(_residual_block, tasks)
        else:
            out = [_residual_block(t) for t in tasks]
        self.history_.n_diverged += sum(d for _, d in out)
        if any(d for _, d in out):
            log.warning("a simulation diverged during the fit; penalised with a large residual")
        return out

    def _heading_offset(self, x: np.ndarray, exp: Experiment) -> float:
        i = self._heading_index.get(exp.trial_id)
        return 0.0 if i is None else float(x[i])

    def skip_seconds(self, exp: Experiment) -> float:
        """Length of ``exp``'s start-up left out of the residual (``FitOptions.startup``)."""
        if self.startup_mode_ != "skip":
            return 0.0
        return self.options.startup_cycles / exp.tail_beat_frequency

    def _tasks(self, x: np.ndarray, experiments: Sequence[Experiment]) -> list:
        coefs, exts = self._coefficients(x)
        return [(e, coefs, self.outputs, self.options.sigma_floor, self._params, exts,
                 self._heading_offset(x, e), self.skip_seconds(e)) for e in experiments]

    def _prior_rows(self, x: np.ndarray) -> np.ndarray:
        """(log c - log c_prior) / width of the coefficients with a prior."""
        return np.array([(math.log(max(x[j], 1e-300)) - math.log(c)) / w
                         for j, c, w in self._prior], float)

    def _residuals(self, x: np.ndarray, experiments: Sequence[Experiment]) -> np.ndarray:
        key = tuple(np.round(x, 15))
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        r = np.concatenate([b for b, _ in self._map(self._tasks(x, experiments))]
                           + [self._prior_rows(x)])
        self._cache = (key, r)
        return r

    def _jacobian(self, x: np.ndarray, experiments: Sequence[Experiment]) -> np.ndarray:
        r0 = self._residuals(x, experiments)
        steps = self.options.diff_step * np.maximum(np.abs(x), 1e-2 * (self._hi - self._lo))
        heading_steps = 1e-3 * self.options.heading_bound_rad
        # row range of each experiment's block in the residual vector
        sizes = [e.t.size * len(self.outputs) for e in experiments]
        offs = np.concatenate([[0], np.cumsum(sizes)])
        tasks, where, signs = [], [], []  # where: (column, experiment index) per task
        heading_cols = {i: tid for tid, i in self._heading_index.items()}
        for j in range(x.size):
            xj = x.copy()
            step = heading_steps if j in heading_cols else steps[j]
            sgn = 1.0 if x[j] + step <= self._hi[j] else -1.0  # step away from a bound
            xj[j] += sgn * step
            signs.append(sgn * step)
            # a heading nuisance moves only its own trial's residuals
            ks = [k for k, e in enumerate(experiments)
                  if j not in heading_cols or e.trial_id == heading_cols[j]]
            all_tasks = self._tasks(xj, experiments)
            tasks.extend(all_tasks[k] for k in ks)
            where.extend((j, k) for k in ks)
        blocks = self._map(tasks)
        J = np.zeros((r0.size, x.size))
        for (j, k), (b, _) in zip(where, blocks, strict=True):
            a, c = offs[k], offs[k + 1]
            J[a:c, j] = (b - r0[a:c]) / signs[j]
        for row, (j, _, w) in enumerate(self._prior):  # d/dc (log c) / w, exactly
            J[offs[-1] + row, j] = 1.0 / (max(x[j], 1e-300) * w)
        return J

    def _solve(self, x0: np.ndarray, experiments: list[Experiment]) -> Any:
        return least_squares(
            self._residuals, x0, jac=self._jacobian, bounds=(self._lo, self._hi),
            method="trf", x_scale="jac", max_nfev=self.options.max_nfev,
            args=(experiments,), ftol=1e-8, xtol=1e-8, gtol=1e-8,
        )

    # ---- public API ---------------------------------------------------------------------
    def get_params(self) -> dict[str, Any]:
        """The ``__init__`` arguments (scikit-learn convention)."""
        return {"options": self.options, "parallel": self.parallel,
                "extensions": self.extensions, "extension_params": self.extension_params,
                "params": self.params}

    def fit_values(
        self, experiments: Sequence[Experiment], x0: dict[str, float] | None = None
    ) -> tuple[dict[str, float], bool]:
        """Least squares only (no Jacobian analysis, no report): (values, converged).

        Used by the bootstrap, whose replicates start at the original solution ``x0``
        (name -> value; names absent from it start at their default).
        """
        experiments = list(experiments)
        self._setup(experiments)
        self.history_ = FitHistory()
        self._cache = None
        self._pool = None
        start = self.start_.copy()
        for i, name in enumerate(self.names_):
            if x0 and name in x0:
                start[i] = x0[name]
        self._scale_prior(experiments)
        sol = self._solve(self._inside(start), experiments)
        ok = bool(sol.status > 0) and self.history_.n_diverged == 0
        return dict(zip(self.names_, map(float, sol.x), strict=True)), ok

    def fit(self, experiments: Sequence[Experiment]) -> GreyBoxIdentifier:
        """Estimate the free coefficients jointly on ``experiments``."""
        experiments = list(experiments)
        if not experiments:
            raise ValueError("fit needs at least one experiment")
        self._setup(experiments)
        self.history_ = FitHistory()
        self._cache = None
        t0 = time.perf_counter()
        with executor(self.parallel.scheduler, workers=self.parallel.workers) as pool:
            self._pool = None if isinstance(pool, SerialExecutor) else pool
            self._scale_prior(experiments)
            self._fit_all(experiments)
        self._pool = None
        return self._finish(experiments, t0)

    def _fit_all(self, experiments: list[Experiment]) -> None:
        """Least squares from each start; keeps the best, with its Jacobian."""
        starts = [self.start_]
        rng = np.random.default_rng(self.options.random_state)
        for _ in range(self.options.multi_start):
            lo = np.maximum(self._lo, 1e-6)
            u = np.exp(rng.uniform(np.log(lo), np.log(np.maximum(self._hi, 2e-6))))
            for i in self._heading_index.values():
                u[i] = 0.0  # nuisances start at the measured heading
            starts.append(self._inside(u))
        best = None
        self.starts_ = []
        for x0 in starts:
            sol = self._solve(x0, experiments)
            self.starts_.append({"start": x0.tolist(), "cost": float(sol.cost),
                                 "x": sol.x.tolist(), "status": int(sol.status)})
            if best is None or sol.cost < best.cost:
                best = sol
        self.result_ = best
        # Jacobian at the solution for the uncertainty analysis
        self.jacobian_ = self._jacobian(best.x, experiments)
        self.residuals_ = self._residuals(best.x, experiments)

    def _finish(self, experiments: list[Experiment], t0: float) -> GreyBoxIdentifier:
        best = self.result_
        self.history_.seconds = time.perf_counter() - t0
        self.x_ = best.x
        self.coef_ = {n: float(v) for n, v in zip(self.names_, best.x, strict=True)}
        self.coefficients_ = self._coefficients(best.x)[0]
        self.cost_ = float(best.cost)
        self.success_ = bool(best.success) and self.history_.n_diverged == 0
        self.status_ = int(best.status)
        self.message_ = str(best.message)
        self.n_samples_ = int(self.residuals_.size) - len(self._prior)
        # the rows that count: start-up samples left out are exact zeros
        n_skipped = sum(int(np.sum(e.t < e.t[0] + self.skip_seconds(e))) for e in experiments)
        self.n_used_ = self.n_samples_ - n_skipped * len(self.outputs)
        self.experiments_ = [e.trial_id for e in experiments]
        self._experiment_map = {e.trial_id: e for e in experiments}
        from pipeline.identification.identifiability import identifiability_report

        self.report_ = identifiability_report(self, experiments)
        self.coef_std_ = self.report_["std"]
        self.coef_corr_ = self.report_["correlation"]
        return self

    def predict(self, experiment: Experiment) -> pd.DataFrame:
        """Simulated outputs of ``experiment`` with the fitted coefficients."""
        coefs, exts = self._coefficients(self.x_)
        experiment = _turned(experiment, self._heading_offset(self.x_, experiment))
        sim, diverged = simulate_experiment(experiment, coefs, params=self._params,
                                            extensions=exts)
        df = pd.DataFrame({"t": experiment.t, **sim})
        df.attrs["diverged"] = diverged
        return df

    def score(self, experiments: Sequence[Experiment], output: str = "vx") -> float:
        """Mean fit percentage (nlgreyest ``compare``) of ``output`` over experiments."""
        return float(np.mean([fit_percent(e.outputs[output], self.predict(e)[output])
                              for e in experiments]))

    def to_dict(self) -> dict[str, Any]:
        """Everything ``params.json`` records about the fit."""
        rep = self.report_
        return {
            "coefficients": self.coefficients_,
            "free": list(self.names_),
            "fixed": {k: v for k, v in self._fixed.items() if k not in self.names_},
            "bounds": self.bounds_,
            "start": {n: float(v) for n, v in zip(self.names_, self.start_, strict=True)},
            "std": rep["std"],
            "std_autocorrelation_corrected": rep["std_corrected"],
            "correlation": rep["correlation"],
            "identifiability": {k: v for k, v in rep.items()
                                if k not in ("std", "correlation", "std_corrected")},
            "converged": self.success_,
            "status": self.status_,
            "message": self.message_,
            "cost": self.cost_,
            "n_samples": self.n_samples_,
            "n_samples_used": self.n_used_,
            "startup": {"option": self.options.startup, "mode": self.startup_mode_,
                        "cycles": self.options.startup_cycles
                        if self.startup_mode_ == "skip" else 0.0,
                        "seconds_left_out": {e: self.skip_seconds(x) for e, x in
                                             self._experiment_map.items()}},
            "initial_heading": self.options.initial_heading,
            "heading_offsets_rad": {tid: float(self.x_[i])
                                    for tid, i in self._heading_index.items()},
            "prior": self.prior_summary(),
            "n_simulations": self.history_.n_simulations,
            "n_diverged": self.history_.n_diverged,
            "seconds": self.history_.seconds,
            "experiments": self.experiments_,
            "outputs": list(self.outputs),
            "messages": self.messages_,
            "multi_start": self.starts_,
        }


def heading_name(trial_id: str) -> str:
    """Name of a trial's start-heading nuisance parameter in ``coef_``."""
    return f"heading_offset[{trial_id}]"


def fit_percent(measured: np.ndarray, simulated: np.ndarray) -> float:
    """nlgreyest ``compare`` fit: 100 (1 - ||y - y_sim|| / ||y - mean(y)||)."""
    y = np.asarray(measured, float)
    s = np.asarray(simulated, float)
    m = np.isfinite(y) & np.isfinite(s)
    den = np.linalg.norm(y[m] - y[m].mean())
    if den == 0 or not m.any():
        return float("nan")
    return float(100.0 * (1.0 - np.linalg.norm(y[m] - s[m]) / den))


def rmse(measured: np.ndarray, simulated: np.ndarray) -> float:
    m = np.isfinite(measured) & np.isfinite(simulated)
    return float(math.sqrt(np.mean((measured[m] - simulated[m]) ** 2))) if m.any() else math.nan
