"""Commanded against measured joint motion: the table, the figure and the report lines.

The estimation stage measures per trial the joints' amplitudes and the phase lag xi
from the tracker's whole-body fit (states summary key ``joints``,
:mod:`pipeline.estimation.joints`).  The CPG commands the servo joints' steady
amplitudes ``c sqrt(A_i)`` and the lag xi (sidecar); the passive joint J3 is not
commanded -- its amplitude and lag behind J2 show the spring's response.  A servo that
lags or saturates, or joint damping, shows here directly, before any model fit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.model.params import FishParams

#: measured-minus-commanded xi (deg) above which the report points it out
XI_WARN_DEG = 5.0
#: measured/commanded amplitude off by more than this fraction is pointed out
AMPLITUDE_WARN = 0.1

COLUMNS = ["trial_id", "joint", "ks_gmm_per_deg", "omega", "xi_commanded_deg",
           "phi1_commanded_deg", "phi2_commanded_deg", "phi1_amplitude_deg",
           "phi1_amplitude_std_deg", "phi2_amplitude_deg", "phi2_amplitude_std_deg",
           "phi3_amplitude_deg", "phi3_amplitude_std_deg", "xi_deg", "xi_std_deg",
           "passive_lag_deg", "passive_lag_std_deg", "n_frames"]  # fmt: skip


def joint_table(states: str | Path, videos: str | Path, trial_ids: list[str],
                params: FishParams) -> pd.DataFrame:  # fmt: skip
    """One row per trial whose states summary has measured joints (empty: none has)."""
    a1, a2 = params.cpg.amplitudes_deg
    rows = []
    for tid in trial_ids:
        summ, side = Path(states) / f"{tid}.json", Path(videos) / f"{tid}.json"
        if not summ.is_file() or not side.is_file():
            continue
        joints = json.loads(summ.read_text()).get("joints")
        if not joints:
            continue
        sc = json.loads(side.read_text())
        row = {"trial_id": tid, "joint": sc.get("joint"),
               "ks_gmm_per_deg": sc.get("ks_gmm_per_deg"), "omega": sc.get("omega"),
               "xi_commanded_deg": sc.get("xi_deg"), "phi1_commanded_deg": a1,
               "phi2_commanded_deg": a2}  # fmt: skip
        row.update({k: joints.get(k) for k in COLUMNS if k in joints})
        rows.append(row)
    return pd.DataFrame(rows, columns=COLUMNS)


def joint_figure(table: pd.DataFrame):
    """Three panels: measured against commanded xi; the servo joints' amplitudes
    against the commanded ones; the passive joint's amplitude against Ks."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6), constrained_layout=True)
    xc = table.xi_commanded_deg.to_numpy(float)
    jit = 0.8 * (table.index.to_numpy() % 5 - 2)  # spread equal settings apart
    ax[0].errorbar(xc + jit, table.xi_deg, yerr=2 * table.xi_std_deg, fmt="o", ms=4,
                   alpha=0.8, label="measured ±2σ")  # fmt: skip
    lim = [min(0, np.nanmin(xc) - 10), np.nanmax(xc) + 10]
    ax[0].plot(lim, lim, "k--", lw=1, label="commanded")
    ax[0].set(xlabel="commanded ξ (deg)", ylabel="measured ξ = phase φ1 − phase φ2 (deg)",
              title="phase lag of the rear servo joint")
    ax[0].legend(loc="upper left", fontsize=9)
    order = np.arange(len(table))
    for k, c in ((1, "C0"), (2, "C1")):
        ax[1].errorbar(order, table[f"phi{k}_amplitude_deg"],
                       yerr=2 * table[f"phi{k}_amplitude_std_deg"], fmt="o", ms=3, color=c,
                       label=f"φ{k} measured ±2σ")  # fmt: skip
        ax[1].axhline(float(table[f"phi{k}_commanded_deg"].iloc[0]), color=c, ls="--", lw=1,
                      label=f"φ{k} commanded")  # fmt: skip
    ax[1].set(xlabel="trial (table order)", ylabel="amplitude (deg)",
              title="servo joint amplitudes")  # fmt: skip
    ax[1].legend(loc="lower left", fontsize=8, ncol=2)
    ks = table.ks_gmm_per_deg.astype(float)
    for om in sorted(table.omega.dropna().unique()):
        m = table.omega == om
        ax[2].errorbar(ks[m].fillna(0.0) + 0.0, table.phi3_amplitude_deg[m],
                       yerr=2 * table.phi3_amplitude_std_deg[m], fmt="o", ms=4, alpha=0.8,
                       label=f"ω = {om:g}")  # fmt: skip
    ax[2].set(xlabel="Ks (g·mm/deg; 0 = rigid JN4)", ylabel="φ3 amplitude (deg)",
              title="passive joint response")  # fmt: skip
    ax[2].legend(loc="upper right", fontsize=8, title="CPG ω (rad/s)", title_fontsize=8)
    return fig


def joint_lines(table: pd.DataFrame, figure: str | None) -> list[str]:
    """The report's section on the measured joint motion (empty table: one line)."""
    lines = ["## Joint motion: commanded against measured", ""]
    if table.empty:
        return [*lines, "No trial has measured joint angles (the tracks carry no phi1..phi3: "
                "another tracker's files, or the whole-body fit switched off).", ""]
    d_xi = table.xi_deg - table.xi_commanded_deg
    r1 = table.phi1_amplitude_deg / table.phi1_commanded_deg - 1
    r2 = table.phi2_amplitude_deg / table.phi2_commanded_deg - 1
    med = lambda s: float(np.nanmedian(s))  # noqa: E731
    n_off = int((d_xi.abs() > XI_WARN_DEG).sum())
    lines += [
        f"Measured by the whole-body fit in {len(table)} trials (after the first "
        "3 s). The paper never measured these.",
        "",
        f"- ξ measured − commanded: median {med(d_xi):+.1f}°, "
        f"{n_off} trial{'' if n_off == 1 else 's'} beyond ±{XI_WARN_DEG:g}° "
        f"(median ±1σ {med(table.xi_std_deg):.1f}°)",
        f"- φ1 amplitude {med(table.phi1_amplitude_deg):.1f}° (commanded "
        f"{float(table.phi1_commanded_deg.iloc[0]):.1f}°, median {100 * med(r1):+.1f} %); "
        f"φ2 {med(table.phi2_amplitude_deg):.1f}° (commanded "
        f"{float(table.phi2_commanded_deg.iloc[0]):.1f}°, {100 * med(r2):+.1f} %)",
        f"- φ3 (passive) amplitude {np.nanmin(table.phi3_amplitude_deg):.1f}–"
        f"{np.nanmax(table.phi3_amplitude_deg):.1f}°, lag behind φ2 median "
        f"{med(table.passive_lag_deg):.0f}°",
    ]
    off = table[(d_xi.abs() > XI_WARN_DEG + 2 * table.xi_std_deg)
                | (r1.abs() > AMPLITUDE_WARN) | (r2.abs() > AMPLITUDE_WARN)]  # fmt: skip
    if len(off):
        names = ", ".join(off.trial_id.head(6)) + (" …" if len(off) > 6 else "")
        moves = "trial moves" if len(off) == 1 else "trials move"
        lines.append(f"- **{len(off)} {moves} differently from the command** "
                     f"(ξ beyond {XI_WARN_DEG:g}° + 2σ or an amplitude beyond "
                     f"{100 * AMPLITUDE_WARN:.0f} %): {names}. Servo lag, saturation or "
                     "joint damping would show this way, and so does a whole-body fit "
                     "that settled in a wrong basin, which the σ does not cover (on the "
                     "virtual tank's 48 default trials ξ is off by up to 5°, φ2 by up to "
                     "7° RMS, worst on a black fin over blue tiles: "
                     "docs/decisions/vision-body-fit-fin-colour.md). Check their tracks' "
                     "overlays before reading physics into them.")
    if figure:
        lines += ["", f"![joint motion](figures/{figure})"]
    return [*lines, ""]
