"""Figures of the gap diagnosis (PNG, labelled axes and units)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.gap.core import SIGNALS  # noqa: E402
from pipeline.gap.where import wall_distance  # noqa: E402
from pipeline.io import atomic_write_bytes  # noqa: E402

LABEL = {"vx": "$V_x$", "vy": "$V_y$"}
JOINT_COLOURS = {"JN1": "tab:blue", "JN2": "tab:orange", "JN3": "tab:green", "JN4": "tab:red"}


def _save(fig, path: Path) -> str:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path.name


def fig_residuals(d: dict, out: Path) -> str:
    objs = d["_objects"]
    # one row per trial: the fitted subset only (a 48-trial folder would be 48 rows)
    exps = [e for e in objs["experiments"] if d["trials"][e.trial_id].get("fitted", True)]
    null = objs["candidates"]["null"]
    k = len(exps)
    fig, axes = plt.subplots(k, 2, figsize=(11, 1.6 * k + 1), sharex=True, squeeze=False,
                             constrained_layout=True)
    for i, e in enumerate(exps):
        for j, s in enumerate(SIGNALS):
            ax = axes[i, j]
            sig = d["noise_floor"]["per_trial"][e.trial_id][s]
            ax.fill_between(e.t, -2 * sig, 2 * sig, color="0.85", label="±2σ noise")
            ax.plot(e.t, objs["published_residuals"][e.trial_id][s], color="0.55", lw=0.7,
                    label="published model")
            ax.plot(e.t, null.insample_residuals_[e.trial_id][s], color="tab:blue", lw=0.8,
                    label="refit null")
            ax.set_ylabel(f"{e.trial_id}\nres. (m/s)", fontsize=7)
            ax.tick_params(labelsize=7)
            if i == 0:
                ax.set_title(f"residual {LABEL[s]} (measured − model)")
    axes[0, 0].legend(fontsize=7, loc="upper right", ncol=3)
    for j in range(2):
        axes[-1, j].set_xlabel("time (s)")
    return _save(fig, out / "residuals.png")


def fig_harmonics(d: dict, out: Path) -> str:
    dec = d["_objects"]["where"]["decomposition"]["refit"]
    ids = list(dec)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    hs = ("0", "f", "2f", "3f")
    w = 0.8 / max(len(ids), 1)
    for j, s in enumerate(SIGNALS):
        ax = axes[j]
        for i, t in enumerate(ids):
            amps = [dec[t][s][f"harmonic_{h}"]["value"] * 1e3 for h in hs]
            ax.bar(np.arange(4) + i * w, amps, w, label=t)
        # noise-level amplitude: the std error of a harmonic amplitude, times 3
        se = [3 * dec[t][s]["harmonic_f"]["value"] / max(dec[t][s]["harmonic_f"]["z"], 1e-9)
              for t in ids]
        ax.axhline(np.median(se) * 1e3, color="k", ls="--", lw=1, label="3 × noise std error")
        ax.set_xticks(np.arange(4) + 0.4 - w / 2, ["mean (0)", "f", "2f", "3f"])
        ax.set_ylabel("residual amplitude (mm/s)")
        ax.set_xlabel("harmonic of the tail-beat frequency")
        ax.set_title(f"{LABEL[s]}: residual harmonics of the refit null")
    axes[1].legend(fontsize=6, ncol=2)
    return _save(fig, out / "harmonics.png")


def fig_phase_folded(d: dict, out: Path) -> str:
    dec = d["_objects"]["where"]["decomposition"]["refit"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for j, s in enumerate(SIGNALS):
        ax = axes[j]
        for t in dec:
            b = np.asarray(dec[t][s]["phase_folded"]["bins"]) * 1e3
            ph = (np.arange(b.size) + 0.5) * 360 / b.size
            ax.plot(ph, b, marker=".", lw=1, label=t)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("tail-beat phase (deg)")
        ax.set_ylabel("mean residual (mm/s)")
        ax.set_title(f"{LABEL[s]} residual folded over the tail-beat cycle (refit null)")
    axes[1].legend(fontsize=6, ncol=2)
    return _save(fig, out / "phase_folded.png")


def fig_wall(d: dict, out: Path) -> str:
    objs = d["_objects"]
    null = objs["candidates"]["null"]
    edges = np.arange(0.0, 2.01, 0.25)
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for s, c in zip(SIGNALS, ("tab:blue", "tab:orange"), strict=True):
        dist = np.concatenate([wall_distance(e) for e in objs["experiments"]])
        res = np.concatenate([null.insample_residuals_[e.trial_id][s]
                              for e in objs["experiments"]])
        rms = [np.sqrt(np.nanmean(res[(dist >= a) & (dist < b)] ** 2)) * 1e3
               if np.any((dist >= a) & (dist < b)) else np.nan
               for a, b in zip(edges[:-1], edges[1:], strict=True)]
        ax.plot(edges[:-1] + 0.125, rms, marker="o", color=c, label=f"{LABEL[s]} refit null")
    ax.axhline(d["noise_floor"]["pooled"]["combined"] * 1e3, color="k", ls="--",
               label="noise floor")
    ax.set_xlabel("distance of the head to the nearest wall (m)")
    ax.set_ylabel("residual RMS (mm/s)")
    ax.set_title("residual against tank position")
    ax.legend(fontsize=8)
    return _save(fig, out / "wall_proximity.png")


def fig_regime(d: dict, out: Path) -> str:
    w = d["_objects"]["where"]
    dec = w["decomposition"]["refit"]
    exps = d["_objects"]["experiments"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    for ax, (s, feat, lab) in zip(axes, (("vx", "mean_offset", "steady $V_x$ offset"),
                                         ("vx", "harmonic_2f", "$V_x$ residual at 2f"),
                                         ("vy", "harmonic_f", "$V_y$ residual at f")),
                                  strict=True):
        for e in exps:
            v = dec[e.trial_id][s][feat]["value"] * 1e3
            ax.scatter(e.tail_beat_frequency, v, color=JOINT_COLOURS.get(e.joint, "k"),
                       marker="o" if e.xi_deg < 40 else "^", s=40)
        ax.set_xlabel("tail-beat frequency (Hz)")
        ax.set_ylabel(f"{lab} (mm/s)")
        ax.axhline(0, color="k", lw=0.5)
    handles = [plt.Line2D([], [], color=c, marker="o", ls="", label=j)
               for j, c in JOINT_COLOURS.items()]
    handles += [plt.Line2D([], [], color="k", marker=m, ls="", label=lab)
                for m, lab in (("o", "ξ < 40°"), ("^", "ξ ≥ 40°"))]
    axes[0].legend(handles=handles, fontsize=7)
    fig.suptitle("residual features across the regime (refit null)")
    return _save(fig, out / "regime_trends.png")


def fig_drift(d: dict, out: Path) -> str | None:
    drift = d["_objects"]["where"]["drift"]
    if not drift:
        return None
    exps = d["_objects"]["experiments"]
    names = list(next(iter(drift.values()))["coefficients"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.8), squeeze=False,
                             constrained_layout=True)
    pooled = d["null"]["coefficients"]
    for ax, k in zip(axes[0], names, strict=True):
        for e in (e for e in exps if e.trial_id in drift):  # drift: the fitted subset
            c = drift[e.trial_id]["coefficients"][k]
            sd = drift[e.trial_id]["std"].get(k)
            ax.errorbar(e.tail_beat_frequency, c, yerr=sd if sd else None,
                        color=JOINT_COLOURS.get(e.joint, "k"),
                        marker="o" if e.xi_deg < 40 else "^", capsize=2)
        ax.axhline(pooled[k], color="k", ls="--", lw=1, label="pooled fit")
        ax.set_xlabel("tail-beat frequency (Hz)")
        ax.set_ylabel(f"{k} (dimensionless)")
        ax.set_title(f"{k} fitted on each trial alone")
    handles = [plt.Line2D([], [], color="k", ls="--", label="pooled fit")]
    handles += [plt.Line2D([], [], color=c, marker="o", ls="", label=j)
                for j, c in JOINT_COLOURS.items()]
    handles += [plt.Line2D([], [], color="k", marker=m, ls="", label=lab)
                for m, lab in (("o", "ξ < 40°"), ("^", "ξ ≥ 40°"))]
    axes[0][0].legend(handles=handles, fontsize=7)
    return _save(fig, out / "coefficient_drift.png")


def fig_ranking(d: dict, out: Path) -> str:
    rk = d["ranking"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    names = [r["effect"] for r in rk]
    vals = [r["heldout_rmse"]["combined"] * 1e3 for r in rk]
    cols = ["tab:green" if r["effect"] == d["verdict"]["effect"] else
            ("0.5" if r["effect"] in ("null", "catch_all") else "tab:blue") for r in rk]
    y = np.arange(len(names))
    axes[0].barh(y, vals, color=cols)
    axes[0].axvline(d["noise_floor"]["pooled"]["combined"] * 1e3, color="k", ls="--",
                    label="noise floor")
    axes[0].set_yticks(y, names, fontsize=8)
    axes[0].invert_yaxis()
    axes[0].set_xlabel("held-out RMSE of $V_x$, $V_y$ (mm/s)")
    axes[0].set_title("candidates on held-out trials (leave one out)")
    axes[0].legend(fontsize=8)
    g = [r["gap_closed"] if r["gap_closed"] is not None and math.isfinite(r["gap_closed"])
         else 0.0 for r in rk]
    axes[1].barh(y, g, color=cols)
    axes[1].set_yticks(y, names, fontsize=8)
    axes[1].invert_yaxis()
    axes[1].set_xlim(min(-0.2, min(g)), 1.05)
    axes[1].axvline(0, color="k", lw=0.5)
    axes[1].set_xlabel("gap closed G (fraction of null − noise floor)")
    axes[1].set_title(f"verdict: {d['verdict']['effect']}")
    return _save(fig, out / "ranking.png")


def fig_before_after(d: dict, out: Path) -> str:
    ids = list(d["trials"])
    by = {r["effect"]: r for r in d["ranking"]}
    v = d["verdict"]["effect"]
    fig, ax = plt.subplots(figsize=(max(7, 0.9 * len(ids) + 2), 4.2), constrained_layout=True)
    x = np.arange(len(ids))
    series = [("published", [d["baseline"]["per_trial"][t]["combined"] for t in ids], "0.6"),
              ("refit null (held out)",
               [by["null"]["per_trial"][t]["heldout_rmse"]["combined"] for t in ids],
               "tab:blue")]
    if v in by and v != "null":
        series.append((f"+ {v} (held out)",
                       [by[v]["per_trial"][t]["heldout_rmse"]["combined"] for t in ids],
                       "tab:green"))
    w = 0.8 / len(series)
    for i, (lab, vals, c) in enumerate(series):
        ax.bar(x + i * w, np.array(vals) * 1e3, w, label=lab, color=c)
    fl = [d["noise_floor"]["per_trial"][t]["combined"] * 1e3 for t in ids]
    ax.plot(x + 0.4 - w / 2, fl, "k_", ms=20, mew=2, label="noise floor")
    ax.set_xticks(x + 0.4 - w / 2, ids, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("RMSE of $V_x$, $V_y$ (mm/s)")
    ax.set_yscale("log")
    ax.set_title("before / after per trial")
    ax.legend(fontsize=8)
    return _save(fig, out / "before_after.png")


def make_figures(d: dict[str, Any], out_dir: str | os.PathLike) -> list[str]:
    """All figures of a diagnosis (needs ``d["_objects"]``); returns their file names."""
    out = Path(out_dir)
    names = [fig_ranking(d, out), fig_before_after(d, out), fig_residuals(d, out)]
    if "where" in d["_objects"]:
        names += [fig_harmonics(d, out), fig_phase_folded(d, out), fig_wall(d, out),
                  fig_regime(d, out)]
        dr = fig_drift(d, out)
        if dr:
            names.append(dr)
    return names
