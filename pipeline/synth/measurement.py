"""Measurement-error model: Kalman-like states from truth without rendering video.

The gap benchmark and the identification tests need many folders; rendering and
tracking each is the expensive route.  :func:`states_from_truth` draws the estimation
stage's errors from a :class:`MeasurementErrorModel` instead: a bias, and coloured
(first-order autoregressive, correlation time ``tau_s``) noise on Vx, Vy -- the Kalman
smoother's errors are not white, they are low-passed -- with its std reported per
sample as the estimation stage does -- and, optionally, the measurement chain's own
gait-locked lines: per signal and tail-beat harmonic k = 1..4 a line
``a cos(k psi(t) + p)`` locked to the truth's tail-beat phase psi, its amplitude drawn per
trial (log-normal around the measured median, spread from the measured maximum) and its
phase uniformly.  The tracker's head-CM estimate makes such lines on rendered video
(issue 21); smooth noise alone has none, and a gap benchmark without them would not see
the false alarms video gives.  The model's numbers default to typical values and are
meant to be replaced by those the vision benchmark measures (``results/bench/vision.json``,
keys ``error_model`` and ``measurement.gait_locked_error_mm_s``).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
import pandas as pd

#: the tracker's gait-locked lines on the default folder (48 trials, states minus truth
#: after the first 3 s, issue 21): signal -> "kf" -> {"median", "max"} in mm/s, the
#: shape of ``vision.json``'s ``measurement.gait_locked_error_mm_s``
TYPICAL_LINES_MM_S: dict[str, dict[str, dict[str, float]]] = {
    "vx": {"1f": {"median": 0.23, "max": 0.72}, "2f": {"median": 1.83, "max": 7.08},
           "3f": {"median": 0.10, "max": 0.43}, "4f": {"median": 1.97, "max": 3.69}},
    "vy": {"1f": {"median": 0.64, "max": 3.11}, "2f": {"median": 0.19, "max": 0.90},
           "3f": {"median": 1.28, "max": 4.12}, "4f": {"median": 0.16, "max": 0.52}},
}
#: a maximum over ~48 trials lies ~2.2 standard deviations above the median (log scale)
_MAX_OVER_MEDIAN_SIGMAS = 2.2


@dataclass(frozen=True)
class MeasurementErrorModel:
    """Errors of the estimated states: std (m/s, m, Hz), correlation time (s), bias.

    The defaults are the vision benchmark's measured errors on the default folder
    (``vision.json`` ``error_model``); ``frequency_std`` is the spread over trials of the
    measured mean tail-beat frequency, drawn once per trial
    (docs/decisions/measurement-error-defaults.md).
    """

    velocity_std: float = 0.003
    velocity_tau_s: float = 0.08
    velocity_bias: tuple[float, float] = (0.0, 0.0)
    position_std: float = 0.0015
    position_tau_s: float = 0.3
    frequency_std: float = 0.001
    #: gait-locked lines, signal -> "kf" -> {"median", "max"} (mm/s); None: no lines
    harmonic_lines_mm_s: dict[str, dict[str, dict[str, float]]] | None = field(
        default=None, hash=False, compare=False)

    @classmethod
    def from_bench(cls, path: str | os.PathLike, *,
                   default_lines: dict | None = None) -> MeasurementErrorModel:
        """The model measured by the vision benchmark, or the defaults if absent.

        The lines come from the benchmark's ``measurement.gait_locked_error_mm_s`` when it
        has them, else ``default_lines`` (e.g. :data:`TYPICAL_LINES_MM_S`; None: none).
        """
        p = Path(path)
        doc = json.loads(p.read_text()) if p.is_file() else {}
        data = doc.get("error_model") or {}
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        if "velocity_bias" in known:
            known["velocity_bias"] = tuple(known["velocity_bias"])
        measured = (doc.get("measurement") or {}).get("gait_locked_error_mm_s")
        known["harmonic_lines_mm_s"] = measured if _has_lines(measured) else default_lines
        return cls(**known)

    def line_allowance(self, quantile: float = 0.9) -> dict[str, Any] | None:
        """The lines' ``quantile`` amplitude per signal and harmonic (m/s), in the shape
        of ``measurement_floor.json`` -- what a calibration pass of this measurement
        would find, for the gap diagnosis of states drawn from this model."""
        if not self.harmonic_lines_mm_s:
            return None
        z = NormalDist().inv_cdf(quantile)
        al = {s: {k[:-1]: 1e-3 * m * math.exp(z * sd) for k, (m, sd) in h.items()}
              for s, h in _line_laws(self.harmonic_lines_mm_s).items()}
        return {"allowance": al, "source": "measurement-error model (state-space route)",
                "allowance_rule": f"{quantile:g} quantile of the model's line amplitudes"}

    def to_dict(self) -> dict:
        return asdict(self)


def _has_lines(lines: Any) -> bool:
    return bool(lines) and all(isinstance(v, dict) and v for v in lines.values())


def _line_laws(lines: dict[str, dict[str, dict[str, float]]]
               ) -> dict[str, dict[str, tuple[float, float]]]:
    """signal -> "kf" -> (median mm/s, log-normal sigma) of the line amplitudes."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for s, per in lines.items():
        out[s] = {}
        for k, st in per.items():
            med = float(st.get("median", 0.0))
            top = float(st.get("max", med))
            if not (math.isfinite(med) and med > 0):
                continue
            sd = math.log(top / med) / _MAX_OVER_MEDIAN_SIGMAS if top > med else 0.0
            out[s][k] = (med, sd)
    return out


def gait_locked_lines(truth: pd.DataFrame, lines: dict[str, dict[str, dict[str, float]]],
                      rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One trial's drawn lines (m/s) per signal, locked to the truth's tail-beat phase."""
    t = truth.t.to_numpy(float)
    f = truth.f_tail.to_numpy(float)
    dt = np.r_[0.0, np.diff(t)]
    psi = 2 * math.pi * np.cumsum(np.nan_to_num(f) * dt)
    out = {}
    for s, per in _line_laws(lines).items():
        y = np.zeros(t.size)
        for k, (med, sd) in sorted(per.items()):
            a = 1e-3 * med * math.exp(sd * rng.normal())
            y += a * np.cos(int(k[:-1]) * psi + rng.uniform(0, 2 * math.pi))
        out[s] = y
    return out


def _ar1(rng: np.random.Generator, n: int, dt: float, tau: float, std: float) -> np.ndarray:
    # stationary AR(1): x_k = a x_{k-1} + sqrt(1 - a^2) std e_k, a = exp(-dt / tau)
    a = math.exp(-dt / tau) if tau > 0 else 0.0
    e = rng.normal(0.0, std * math.sqrt(1 - a * a), n)
    x = np.empty(n)
    x[0] = rng.normal(0.0, std)
    for k in range(1, n):
        x[k] = a * x[k - 1] + e[k]
    return x


def states_from_truth(
    truth: pd.DataFrame, *, model: MeasurementErrorModel | None = None, seed: int = 0
) -> pd.DataFrame:
    """A states table (contract columns, plus theta0) = truth + drawn errors."""
    model = model or MeasurementErrorModel()
    rng = np.random.default_rng(seed)
    t = truth.t.to_numpy(float)
    n = t.size
    dt = float(np.median(np.diff(t)))
    out = {"t": t}
    for i, (p, v) in enumerate((("x0", "vx"), ("y0", "vy"))):
        out[p] = truth[p].to_numpy() + _ar1(rng, n, dt, model.position_tau_s, model.position_std)
        out[v] = truth[v].to_numpy() + model.velocity_bias[i] + _ar1(
            rng, n, dt, model.velocity_tau_s, model.velocity_std)
    if model.harmonic_lines_mm_s:
        # its own stream: the noise above stays what it was without lines
        drawn = gait_locked_lines(truth, model.harmonic_lines_mm_s,
                                  np.random.default_rng([seed, 21]))
        for s, y in drawn.items():
            out[s] = out[s] + y
    out["f_tail"] = truth.f_tail.to_numpy() + rng.normal(0, model.frequency_std)
    out["theta0"] = truth.theta0.to_numpy() + rng.normal(0, 0.005, n)
    for c, s in (("x0", model.position_std), ("y0", model.position_std),
                 ("vx", model.velocity_std), ("vy", model.velocity_std),
                 ("f_tail", model.frequency_std)):
        out[f"{c}_std"] = np.full(n, s)
    return pd.DataFrame(out)
