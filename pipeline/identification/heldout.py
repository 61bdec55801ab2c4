"""Held-out check of a fit: does the identified model predict the trials it was not fitted on?

Every run of the identification stage simulates each trial of the folder with the fitted
coefficients, as the validation stage does (its own Ks, xi and measured frequency, from
the measured start pose, no nuisance, eq. 18 on the measured samples), and compares the
held-out trials' ΔV with the fitted trials':

    ΔV(trial) = sqrt((ΔVx^2 + ΔVy^2) / 2),   ratio = mean ΔV(held out) / mean ΔV(fitted).

A model that is right up to noise gives about 1; a fit that turned a model-form
difference into wrong coefficients fits its own trials and misses the others (issue 22:
one trial's fit made the model nine times worse in Vx on the other 23).  Above
:data:`HELDOUT_WARN_RATIO` the check warns, naming the worst held-out trials and the
coefficients that moved most from table 4 (|log(fit / paper)|).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline.identification.experiment import Experiment
from pipeline.identification.greybox import simulate_experiment
from pipeline.model.params import HYDRO_NAMES, FishParams

#: held-out over in-sample ΔV above which the report warns
HELDOUT_WARN_RATIO = 2.0
#: trials and coefficients the warning names
N_NAMED = 3


def trial_dv(exp: Experiment, coefficients: dict[str, float],
             params: FishParams | None = None) -> dict[str, float]:
    """ΔVx, ΔVy and ΔV (m/s) of one trial, the validation stage's way."""
    sim, _ = simulate_experiment(exp, coefficients, params=params)
    use = np.ones(exp.t.size, bool) if exp.measured is None else exp.measured
    out = {}
    for o, key in (("vx", "dVx"), ("vy", "dVy")):
        d = exp.outputs[o][use] - sim[o][use]
        d = d[np.isfinite(d)]
        out[key] = float(np.sqrt(np.mean(d**2))) if d.size else math.nan
    out["dV"] = float(math.sqrt((out["dVx"] ** 2 + out["dVy"] ** 2) / 2.0))
    return out


def _mean(rows: dict[str, dict[str, float]], key: str) -> float | None:
    vals = [r[key] for r in rows.values() if math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else None


def moved_most(coefficients: dict[str, float], params: FishParams | None = None,
               names: Sequence[str] | None = None, n: int = N_NAMED) -> list[dict[str, float]]:
    """The coefficients farthest from table 4's identified values, in |log ratio|."""
    paper = (params or FishParams()).hydro.values("identified")
    names = [k for k in (names or HYDRO_NAMES) if k in coefficients and k in paper]
    rows = [{"name": k, "fit": float(coefficients[k]), "paper": float(paper[k]),
             "factor": float(coefficients[k] / paper[k])} for k in names]
    rows.sort(key=lambda r: -abs(math.log(max(r["factor"], 1e-300))))
    return rows[:n]


def heldout_check(fitted: Sequence[Experiment], heldout: Sequence[Experiment],
                  coefficients: dict[str, float], *, params: FishParams | None = None,
                  free: Sequence[str] | None = None) -> dict[str, Any]:
    """The held-out check of ``params.json`` (key ``heldout``).

    Returns in-sample and held-out ΔV per trial and their means, the ratio, and a
    ``warning`` (None when the ratio is at most :data:`HELDOUT_WARN_RATIO` or there is
    no held-out trial) naming the worst held-out trials and the coefficients that moved
    most.
    """
    ins = {e.trial_id: trial_dv(e, coefficients, params) for e in fitted}
    out = {e.trial_id: trial_dv(e, coefficients, params) for e in heldout}
    res: dict[str, Any] = {
        "definition": "dV = sqrt((dVx^2 + dVy^2)/2) per trial (eq. 18, validation-stage "
                      "simulation: measured start pose, no nuisance); ratio = mean over "
                      "held-out trials / mean over fitted trials",
        "in_sample": ins, "heldout": out,
        "in_sample_dV": _mean(ins, "dV"), "heldout_dV": _mean(out, "dV"),
        "in_sample_dVx": _mean(ins, "dVx"), "heldout_dVx": _mean(out, "dVx"),
        "in_sample_dVy": _mean(ins, "dVy"), "heldout_dVy": _mean(out, "dVy"),
        "warn_above": HELDOUT_WARN_RATIO, "warning": None,
    }
    a, b = res["in_sample_dV"], res["heldout_dV"]
    res["ratio"] = (b / a) if (a and b is not None and a > 0) else None
    res["moved_most"] = moved_most(coefficients, params, free)
    worst = sorted(out, key=lambda k: -out[k]["dV"] if math.isfinite(out[k]["dV"]) else 0)
    res["worst_heldout"] = worst[:N_NAMED]
    if res["ratio"] is not None and res["ratio"] > HELDOUT_WARN_RATIO:
        trials = ", ".join(f"{k} ({out[k]['dV']:.3f} m/s)" for k in res["worst_heldout"])
        moved = ", ".join(f"{m['name']} {m['fit']:.3g} (table 4: {m['paper']:.3g})"
                          for m in res["moved_most"])
        res["warning"] = (
            f"held-out check: the model misses the {len(out)} trials it was not fitted on "
            f"by {res['ratio']:.1f} x its error on the {len(ins)} it was fitted on "
            f"(ΔV {b:.3f} vs {a:.3f} m/s): the coefficients may have absorbed a model-form "
            f"difference. Worst held-out: {trials}; moved most: {moved}. Fit on trials "
            "spanning the regime (--selection span), add a prior (--prior table4) or "
            "check the gap section")
    return res


def heldout_sentence(check: dict[str, Any] | None) -> str | None:
    """One sentence for the report stating the held-out check (None without one)."""
    if not check or check.get("ratio") is None:
        return None
    text = (f"Held-out check: ΔV {check['heldout_dV']:.3f} m/s on {len(check['heldout'])} "
            f"trials not fitted vs {check['in_sample_dV']:.3f} m/s on the "
            f"{len(check['in_sample'])} fitted, ratio {check['ratio']:.2f}")
    return text + (" (above 2: see the warnings)." if check.get("warning") else ".")
