"""The wave candidate: ``wave_disturbance`` as a disturbance that turns the robot.

Wall waves have random phases: no deterministic refit predicts them on another trial from
the drive alone.  Their yaw torque turns the robot, and the heading is measured: the
candidate rotates the null model's velocity by the cycle-averaged measured-minus-model
heading, through a first-order lag (the robot swims where it points: gain 1).  One pooled
parameter (the lag), held out like any deterministic candidate; a current or a lens error
moves the robot without turning it so, and the two are told apart
(docs/decisions/gap-wave-turn-model.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import lfilter

from pipeline.gap.core import SIGNALS
from pipeline.gap.library import Candidate, register_candidate
from pipeline.gap.options import GapOptions, WaveOptions
from pipeline.identification.experiment import Experiment


def heading_deviation(exp: Experiment, sim: dict[str, np.ndarray], *,
                      cycles: float | None = None) -> np.ndarray | None:
    """Cycle-averaged measured minus simulated heading (rad), or None without a heading.

    A disturbance that turns the robot (wall waves on the yaw, paper section 4) shows in
    the measured heading; an effect that moves it without turning it (a current, a lens
    error) does not.  This is what separates the two in a Vy residual.  ``cycles``: the
    averaging window in tail-beat cycles (default
    :attr:`WaveOptions.heading_average_cycles`).
    """
    if exp.heading is None or "theta0" not in sim:
        return None
    d = np.asarray(exp.heading, float) - np.asarray(sim["theta0"], float)
    ok = np.isfinite(d)
    if ok.sum() < 3:
        return None
    d = np.interp(np.arange(d.size), np.flatnonzero(ok), d[ok])
    d -= 2 * np.pi * np.round(np.median(d) / (2 * np.pi))
    cycles = WaveOptions().heading_average_cycles if cycles is None else cycles
    n = max(1, int(round(cycles / (exp.tail_beat_frequency * exp.dt))))
    n = min(n | 1, d.size)  # odd: a centred window (an even one lags by half a sample)
    return uniform_filter1d(d, size=n, mode="nearest")


def _lagged(x: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """First-order lag (time constant ``tau``) of ``x``, started at its first value."""
    if tau <= 0:
        return x
    a = math.exp(-dt / tau)
    return lfilter([1 - a], [1, -a], x, zi=[a * x[0]])[0]


def turn_regressor(exp: Experiment, sim: dict[str, np.ndarray], tau: float, *,
                   deviation: np.ndarray | None = None, cycles: float | None = None
                   ) -> dict[str, np.ndarray] | None:
    """Velocity change per unit gain when the swimming direction follows the measured
    turn: (-vy, vx) of the model times the lagged heading deviation (small angles).

    ``deviation``: :func:`heading_deviation` of ``exp`` and ``sim`` when already
    computed (several lags of one trial).
    """
    d = heading_deviation(exp, sim, cycles=cycles) if deviation is None else deviation
    if d is None:
        return None
    d = _lagged(d, tau, exp.dt)
    return {"vx": -np.nan_to_num(sim["vy"]) * d, "vy": np.nan_to_num(sim["vx"]) * d}


def turn_regressors(exp: Experiment, sim: dict[str, np.ndarray], lags: Sequence[float], *,
                    cycles: float | None = None) -> dict[float, dict[str, np.ndarray]] | None:
    """:func:`turn_regressor` at each of ``lags`` (one heading deviation for all)."""
    d = heading_deviation(exp, sim, cycles=cycles)
    if d is None:
        return None
    return {tau: turn_regressor(exp, sim, tau, deviation=d) for tau in lags}


@register_candidate
class WaveCandidate(Candidate):
    """``wave_disturbance`` as a disturbance that turns the robot, seen in its heading.

    Wall waves have random phases: no deterministic refit predicts them on another
    trial from the drive alone.  But the yaw torque they exert turns the robot, and
    the heading is measured: the swimming direction then follows the measured
    heading's deviation from the model's, ``dv = g (R(psi_lag) - I) v_model`` with
    ``psi_lag`` that deviation (cycle-averaged, :func:`heading_deviation`) through a
    first-order lag.  The lag is a pooled parameter, fitted by least squares on the
    null's residuals of the trials the null was fitted on; held out: fitted without
    the trial (those trials) or on all of them (the others).  The gain is 1 -- a turned
    robot swims where it points -- unless ``fit_gain`` (a free gain also takes part of a
    current's gap).  A current or a lens error moves the robot without turning it as the
    turn predicts, so this candidate cannot take their Vy residual.

    Parameters
    ----------
    base : a fitted null :class:`pipeline.gap.candidates.PhysicsCandidate`
    fit_gain : keyword-only; fit the gain (one more parameter) instead of 1
        (default ``options.wave.fit_gain``)
    options : the diagnosis's options (the ``wave`` group is read)

    Attributes
    ----------
    gain_, lag_s_ : the gain (1 unless fitted) and the fitted lag
    insample_residuals_, heldout_residuals_ : trial id -> {signal: residual}
    n_params_ : the base's plus 1 (the lag; 2 with ``fit_gain``)
    amplitude_ : trial id -> RMS of the fitted turn response per signal (m/s)
    """

    name = "wave_disturbance"
    description = "a disturbance that turns the robot, seen in its measured heading"

    def __init__(self, base: Candidate, *, fit_gain: bool | None = None,
                 options: GapOptions | None = None) -> None:
        self.base = base
        self.options = options or GapOptions()
        self.fit_gain = self.options.wave.fit_gain if fit_gain is None else fit_gain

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
        wo = self.options.wave
        regs = {e.trial_id: turn_regressors(e, base.predictions_[e.trial_id], wo.turn_lags_s,
                                            cycles=wo.heading_average_cycles) for e in exps}
        train = [e for e in exps if regs[e.trial_id] is not None and e.trial_id in fitted]

        def solve(trials):
            best = (math.inf, 0.0, 0.0)
            for tau in wo.turn_lags_s:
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
        a = turn_regressor(experiment, sim, self.lag_s_,
                           cycles=self.options.wave.heading_average_cycles)
        if a is not None:
            for s in SIGNALS:
                sim[s] = sim[s] + self.gain_ * a[s]
        return sim

    def describe(self) -> dict:
        return {"turn_gain": self.gain_, "turn_lag_s": self.lag_s_, "turn_rms": self.amplitude_,
                "n_params": self.n_params_}
