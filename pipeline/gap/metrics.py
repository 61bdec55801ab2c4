"""Statistics of the gap diagnosis: which samples are scored, RMSEs, noise floor, gap closed.

A sample whose estimated std is far above its trial's median is not scored: the tracker
lost the fish there and the filter only predicted, so its residual measures the gap in
the track, not in the model (:attr:`pipeline.gap.options.TrialOptions.reliable_std_factor`).
The fits already give such samples almost no weight (1 / sigma).  States with a constant
std (the state-space route) are not affected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline.gap.core import SIGNALS
from pipeline.gap.measurement import allowance_from_floor, remove_measurement_lines
from pipeline.gap.options import TrialOptions
from pipeline.identification.experiment import Experiment


def reliable(exp: Experiment, name: str, options: TrialOptions | None = None) -> np.ndarray:
    """Boolean mask of the samples of signal ``name`` scored in the statistics."""
    if name == "v":
        return reliable(exp, "vx", options) & reliable(exp, "vy", options)
    factor = (options or TrialOptions()).reliable_std_factor
    s = np.asarray(exp.stds[name], float)
    ok = np.isfinite(s)
    if not ok.any():
        return np.ones(s.shape, bool)
    return ok & (s <= factor * float(np.median(s[ok])))


def trial_stats(exps: Sequence[Experiment], res: dict[str, dict[str, np.ndarray]],
                options: TrialOptions | None = None) -> dict[str, np.ndarray]:
    """Per trial: SSE and sample count of vx, vy and speed residuals (reliable samples)."""
    out = {f"sse_{s}": [] for s in (*SIGNALS, "v")}
    out.update({f"n_{s}": [] for s in (*SIGNALS, "v")})
    for e in exps:
        r = res[e.trial_id]
        pvx = e.outputs["vx"] - r["vx"]
        pvy = e.outputs["vy"] - r["vy"]
        rv = e.outputs["v"] - np.hypot(pvx, pvy)
        for s, x in (("vx", r["vx"]), ("vy", r["vy"]), ("v", rv)):
            keep = reliable(e, s, options)
            m = np.isfinite(x) & keep
            diverged = int((~np.isfinite(x) & keep).sum())
            out[f"sse_{s}"].append(float(x[m] @ x[m]) + 1.0 * diverged)  # diverged: 1 m/s
            out[f"n_{s}"].append(int(keep.sum()))
    return {k: np.asarray(v, float) for k, v in out.items()}


def combined(stats: dict[str, np.ndarray], idx: np.ndarray | None = None) -> float:
    sl = slice(None) if idx is None else idx
    sse = stats["sse_vx"][sl].sum() + stats["sse_vy"][sl].sum()
    n = stats["n_vx"][sl].sum() + stats["n_vy"][sl].sum()
    return math.sqrt(sse / max(n, 1))


def rmse_dict(stats: dict[str, np.ndarray], idx=None) -> dict[str, float]:
    sl = slice(None) if idx is None else idx
    out = {s: math.sqrt(stats[f"sse_{s}"][sl].sum() / max(stats[f"n_{s}"][sl].sum(), 1))
           for s in (*SIGNALS, "v")}
    out["combined"] = combined(stats, idx)
    return out


def noise_floor(exps: Sequence[Experiment], options: TrialOptions | None = None
                ) -> dict[str, Any]:
    """RMS of the estimation stage's std per signal (reliable samples), pooled and per trial.

    The std describes the broadband noise; the measurement's gait-locked lines, which it
    does not describe, are the measurement calibration's (:func:`without_measurement_lines`;
    :func:`pipeline.gap.diagnose.diagnose` adds the record under ``"measurement_lines"``).
    """
    per = {}
    for e in exps:
        d = {s: float(np.sqrt(np.nanmean(np.asarray(e.stds[s])[reliable(e, s, options)]
                                         ** 2)))
             for s in (*SIGNALS, "v")}
        d["combined"] = math.sqrt((d["vx"] ** 2 + d["vy"] ** 2) / 2)
        d["unreliable_fraction"] = float(1.0 - reliable(e, "v", options).mean())
        per[e.trial_id] = d
    n = np.array([reliable(e, "v", options).sum() for e in exps], float)
    pooled = {s: float(np.sqrt(np.sum(n * np.array([per[e.trial_id][s] ** 2 for e in exps]))
                               / n.sum())) for s in (*SIGNALS, "v", "combined")}
    return {"pooled": pooled, "per_trial": per}


def without_measurement_lines(exps: Sequence[Experiment],
                              res: dict[str, dict[str, np.ndarray]],
                              lines: dict[str, Any] | None) -> dict[str, dict[str, np.ndarray]]:
    """Residuals with the measurement chain's own lines taken out (soft threshold).

    ``lines``: a measurement-floor record (``measurement_floor.json``); each trial's
    line at k f is shrunk by its ``allowance`` (:func:`remove_measurement_lines`), so a
    line the measurement alone makes is no residual of any candidate.  None or an empty
    allowance: ``res`` unchanged.
    """
    al = {s: allowance_from_floor(lines, s) for s in SIGNALS}
    if not any(al.values()):
        return res
    out = {}
    for e in exps:
        r = res[e.trial_id]
        out[e.trial_id] = dict(r)
        for s in SIGNALS:
            if al[s]:
                out[e.trial_id][s] = remove_measurement_lines(e.t, e.tail_beat_frequency,
                                                              r[s], al[s])
    return out


def measurement_lines_summary(lines: dict[str, Any] | None) -> dict[str, Any]:
    """What the diagnosis records of the measurement floor it used."""
    al = {s: allowance_from_floor(lines, s) for s in SIGNALS}
    if not any(al.values()):
        return {"used": False, "source": None,
                "note": ("no measurement calibration (measurement_floor.json): the floor is "
                         "the estimation std alone; gait-locked lines of the tracker count "
                         "as residual (python -m pipeline.gap.measurement_floor makes one)")}
    return {"used": True, "source": (lines or {}).get("source"),
            "allowance": {s: {str(k): v for k, v in al[s].items()} for s in SIGNALS},
            "rule": (lines or {}).get("allowance_rule"),
            "note": ("every candidate's lines at k f (null included) are shrunk by the "
                     "measurement chain's own amplitude before scoring (soft threshold): "
                     "nothing within it is called a gap")}


def gap_closed(rmse_null: float, rmse_cand: float, floor: float) -> float:
    """G = (RMSE_null - RMSE_cand) / (RMSE_null - floor); NaN when there is no gap."""
    den = rmse_null - floor
    if not (math.isfinite(den) and den > 0.02 * floor):
        return math.nan
    return float((rmse_null - rmse_cand) / den)



def unreliable_trials(experiments: Sequence[Experiment], options: TrialOptions | None = None
                      ) -> dict[str, str]:
    """Trial id -> why, for trials whose noise floor is far above the others'.

    Such a trial's tracking failed over much of it (``options.max_floor_factor``).
    """
    factor = (options or TrialOptions()).max_floor_factor
    per = noise_floor(experiments, options)["per_trial"]
    vals = np.array([per[e.trial_id]["combined"] for e in experiments])
    if vals.size < 3:
        return {}
    med = float(np.median(vals))
    return {e.trial_id: (f"noise floor {v:.3g} m/s is over {factor:g}x the "
                         f"median trial's {med:.3g}: its tracking failed over much of it "
                         "(check its tracks)")
            for e, v in zip(experiments, vals, strict=True)
            if v > factor * med}

