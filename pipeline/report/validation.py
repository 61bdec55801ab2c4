"""Validation: the identified model against every trial, table 5 of the paper (eq. 18).

For each trial the model is simulated with the identified coefficients, the trial's own
Ks, xi and measured tail-beat frequency, from the measured initial pose, and compared on
the trial's time grid:

    dV   = sqrt(1/N sum (V_e(i) - V_s(i))^2)          (RMSE)
    dV_n = dV / (max V_e - min V_e)                      (normalised RMSE)

for Vx, Vy and the speed V = |(Vx, Vy)|.  Rows are named as the paper's v_{i,j} for JN1
(i = 1, 2 for xi = 10, 70 deg; j = (omega - 16) / 2) and "JNk v_{i,j}" for the others.

A trial that failed upstream (:class:`pipeline.status.TrialFailure`) keeps its row, its
numbers empty and its ``status`` column ``failed: <stage>: <reason>`` (``ok`` for the
others), so the table lists every trial of the folder.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from pipeline.identification.experiment import Experiment
from pipeline.identification.greybox import simulate_experiment
from pipeline.model.params import FishParams
from pipeline.status import TrialFailure

#: the column that says whether a row of table 5 holds numbers (``ok``) or why not
STATUS_OK = "ok"


def paper_name(joint: str, omega: float, xi_deg: float) -> str:
    """The paper's v_{i,j} label (i: xi 10 -> 1, 70 -> 2, else xi; j = (omega - 16)/2)."""
    i = {10.0: "1", 70.0: "2"}.get(round(float(xi_deg), 6), f"xi{xi_deg:g}")
    j = (float(omega) - 16.0) / 2.0
    js = f"{int(j)}" if math.isfinite(j) and j == int(j) else f"w{omega:g}"
    base = f"v{i},{js}"
    return base if joint == "JN1" else f"{joint} {base}"


def eq18(measured: np.ndarray, simulated: np.ndarray) -> tuple[float, float]:
    """(RMSE, normalised RMSE) of eq. (18)."""
    m = np.isfinite(measured) & np.isfinite(simulated)
    if m.sum() < 2:
        return math.nan, math.nan
    r = float(np.sqrt(np.mean((measured[m] - simulated[m]) ** 2)))
    span = float(np.max(measured[m]) - np.min(measured[m]))
    return r, (r / span if span > 0 else math.nan)


def steady_speed(t: np.ndarray, x: np.ndarray, y: np.ndarray, f: float, n_cycles: int = 5
                 ) -> float:
    """Mean forward speed over the last ``n_cycles`` whole tail-beat cycles."""
    span = n_cycles / f
    if t[-1] - t[0] < span:
        span = (t[-1] - t[0]) * 0.5
    m = t >= t[-1] - span
    ts, xs, ys = t[m], x[m], y[m]
    ok = np.isfinite(xs) & np.isfinite(ys)
    ts, xs, ys = ts[ok], xs[ok], ys[ok]
    if ts.size < 2:
        return math.nan
    return float(math.hypot(xs[-1] - xs[0], ys[-1] - ys[0]) / (ts[-1] - ts[0]))


def validate(
    experiments: Sequence[Experiment],
    coefficients: dict[str, float],
    *,
    params: FishParams | None = None,
    extensions: Sequence = (),
    failures: Sequence[TrialFailure] = (),
    fitted: Sequence[str] | None = None,
) -> tuple[pd.DataFrame, dict[str, pd.DataFrame]]:
    """Table 5 rows (the failed trials' too, without numbers) and each passing trial's
    measured-vs-model time series.

    ``fitted`` (``params.json``'s ``experiments``) names the trials the coefficients
    were fitted on: their ``role`` is "identification", the others' "validation"
    (default: each trial's sidecar role)."""
    rows, series = [], {}
    for e in experiments:
        sim, diverged = simulate_experiment(e, coefficients, params=params,
                                            extensions=extensions)
        row = {"trial_id": e.trial_id, "mode": paper_name(e.joint, e.omega, e.xi_deg),
               "joint": e.joint, "omega": e.omega, "xi_deg": e.xi_deg,
               "f_tail": e.tail_beat_frequency, "diverged": diverged,
               "role": e.role if fitted is None else
               ("identification" if e.trial_id in fitted else "validation")}
        # long stretches the filter only interpolated are not measurements
        use = np.ones(e.t.size, bool) if e.measured is None else e.measured
        for o, label in (("vx", "Vx"), ("vy", "Vy"), ("v", "V")):
            r, rn = eq18(e.outputs[o][use], sim[o][use])
            row[f"d{label}"] = r
            row[f"d{label}_norm"] = rn
            row[f"noise_{label}"] = float(np.sqrt(np.mean(e.stds[o] ** 2)))
        row["steady_speed_measured"] = steady_speed(e.t, e.outputs["x0"], e.outputs["y0"],
                                                    e.tail_beat_frequency)
        row["steady_speed_model"] = steady_speed(e.t, sim["x0"], sim["y0"],
                                                 e.tail_beat_frequency)
        row["status"] = STATUS_OK
        rows.append(row)
        df = pd.DataFrame({"t": e.t})
        for o in ("vx", "vy", "v", "x0", "y0"):
            df[f"{o}_measured"] = e.outputs[o]
            df[f"{o}_std"] = e.stds[o]
            df[f"{o}_model"] = sim[o]
        series[e.trial_id] = df
    for f in failures:
        mode = paper_name(f.joint, f.omega, f.xi_deg) if f.joint else ""
        rows.append({"trial_id": f.trial_id, "mode": mode, "joint": f.joint,
                     "omega": f.omega, "xi_deg": f.xi_deg, "role": f.role,
                     "status": f.status})
    table = pd.DataFrame(rows)
    if "status" in table:  # last: a compatible extension of the table's columns
        table = table[[c for c in table.columns if c != "status"] + ["status"]]
    if len(table):
        order = {"JN1": 0, "JN2": 1, "JN3": 2, "JN4": 3}
        table["_k"] = table.joint.map(order).fillna(9)
        table = table.sort_values(["_k", "xi_deg", "omega"]).drop(columns="_k")
    return table.reset_index(drop=True), series


def table5_markdown(table: pd.DataFrame) -> str:
    """Table 5 as Markdown, the paper's columns."""
    lines = [
        "| Mode | trial | ΔVx (m/s) | ΔVy (m/s) | ΔV (m/s) | ΔV̄x | ΔV̄y | ΔV̄ |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        status = r.get("status", STATUS_OK)
        if isinstance(status, str) and status != STATUS_OK:
            stage = status.split(":")[1].strip() if status.count(":") >= 2 else status
            lines.append(f"| {r['mode'] or '—'} | {r['trial_id']} | failed ({stage}) "
                         "| — | — | — | — | — |")
            continue
        lines.append(
            f"| {r['mode']}{' (ident.)' if r['role'] == 'identification' else ''} | "
            f"{r['trial_id']} | {r.dVx:.3f} | {r.dVy:.3f} | {r.dV:.3f} | "
            f"{r.dVx_norm:.3f} | {r.dVy_norm:.3f} | {r.dV_norm:.3f} |"
        )
    return "\n".join(lines) + "\n"


def heldout_lines(fit: dict) -> list[str]:
    """The report's statement of the identification's held-out check (``params.json``
    key ``heldout``): held-out over in-sample ΔV and, above 2, what the warning names."""
    from pipeline.identification.heldout import heldout_sentence

    check = fit.get("heldout")
    sentence = heldout_sentence(check)
    if sentence is None:
        return []
    lines = [f"- {sentence}"]
    if check.get("warning"):
        lines.append(f"  **Warning:** {check['warning']}")
    return lines
