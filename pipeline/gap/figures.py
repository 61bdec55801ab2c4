"""Figures of the gap diagnosis (PNG, labelled axes and units).

Every legend sits outside the axes (a figure legend below or above them), so it never
covers data; per-trial figures stay readable for a 48-trial folder (dots per trial, the
builds' means, one row per trial).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.gap.core import SIGNALS  # noqa: E402
from pipeline.gap.options import WhereOptions  # noqa: E402
from pipeline.gap.report import verdict_model  # noqa: E402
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
    fig, axes = plt.subplots(k, 2, figsize=(11, 1.7 * k + 1.2), sharex=True, squeeze=False,
                             layout="constrained")
    for i, e in enumerate(exps):
        for j, s in enumerate(SIGNALS):
            ax = axes[i, j]
            sig = d["noise_floor"]["per_trial"][e.trial_id][s] * 1e3
            ax.fill_between(e.t, -2 * sig, 2 * sig, color="0.85", label="±2σ noise floor")
            ax.plot(e.t, objs["published_residuals"][e.trial_id][s] * 1e3, color="0.5",
                    lw=0.7, label="published model")
            ax.plot(e.t, null.insample_residuals_[e.trial_id][s] * 1e3, color="tab:blue",
                    lw=0.8, label="refit null")
            ax.set_ylabel(f"{e.trial_id}\n(mm/s)", fontsize=8)
            ax.tick_params(labelsize=8)
            if i == 0:
                ax.set_title(f"residual {LABEL[s]} (measured − model)")
    for j in range(2):
        axes[-1, j].set_xlabel("time in the trial (s)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside upper center", ncol=3,
               fontsize=9)
    return _save(fig, out / "residuals.png")


def _strip(ax, x0: float, vals: np.ndarray, colour: str, rng: np.random.Generator) -> None:
    """Per-trial values as jittered dots about ``x0`` and their median as a bar."""
    ax.plot([x0 - 0.16, x0 + 0.16], [np.nanmedian(vals)] * 2, color="k", lw=1.5, zorder=2)
    ax.scatter(x0 + rng.uniform(-0.12, 0.12, vals.size), vals, s=16, color=colour,
               alpha=0.7, lw=0, zorder=3)


def fig_harmonics(d: dict, out: Path) -> str:
    dec_all = d["_objects"]["where"]["decomposition"]
    models = [(m, lab, c) for m, lab, c in (("published", "published model", "0.5"),
                                            ("refit", "refit null", "tab:blue"))
              if m in dec_all]
    hs = ("0", "f", "2f", "3f")
    rng = np.random.default_rng(0)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    for j, s in enumerate(SIGNALS):
        ax = axes[j]
        for i, (m, _, c) in enumerate(models):
            dec = dec_all[m]
            for k, h in enumerate(hs):
                vals = np.array([dec[t][s][f"harmonic_{h}"]["value"] for t in dec]) * 1e3
                _strip(ax, k + (i - 0.5 * (len(models) - 1)) * 0.38, vals, c, rng)
        dec = dec_all[models[-1][0]]
        # noise-level amplitude: the std error of a harmonic amplitude, times 3
        se = [3 * (dec[t][s]["harmonic_f"].get("se") or dec[t][s]["harmonic_f"]["value"]
                   / max(dec[t][s]["harmonic_f"]["z"], 1e-9)) for t in dec]
        ax.axhline(np.median(se) * 1e3, color="k", ls="--", lw=1)
        for k, h in enumerate(hs[1:], 1):  # the measurement chain's own lines, if known
            al = [dec[t][s][f"harmonic_{h}"].get("measurement_allowance") for t in dec]
            al = [a for a in al if a]
            if al:
                ax.plot([k - 0.4, k + 0.4], [np.median(al) * 1e3] * 2, color="tab:red",
                        lw=1.5, ls="-.")
        ax.set_xticks(np.arange(4), ["mean (0)", "f", "2f", "3f"])
        ax.set_ylabel("residual amplitude (mm/s)")
        ax.set_xlabel("harmonic of the tail-beat frequency")
        ax.set_title(f"{LABEL[s]}: residual at the tail-beat harmonics, one dot per trial")
    handles = [plt.Line2D([], [], color=c, marker="o", ls="", label=f"{lab}, per trial")
               for _, lab, c in models]
    handles += [plt.Line2D([], [], color="k", lw=1.5, label="median over the trials"),
                plt.Line2D([], [], color="k", ls="--", lw=1, label="3 × noise std error")]
    if any(e.get("measurement_allowance") for tr in dec_all[models[-1][0]].values()
           for sd in tr.values() for e in sd.values() if isinstance(e, dict)):
        handles.append(plt.Line2D([], [], color="tab:red", ls="-.", lw=1.5,
                                  label="the measurement's own line (allowance)"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 5),
               fontsize=9)
    return _save(fig, out / "harmonics.png")


def fig_phase_folded(d: dict, out: Path) -> str:
    dec = d["_objects"]["where"]["decomposition"]["refit"]
    joint = {e.trial_id: e.joint for e in d["_objects"]["experiments"]}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    for j, s in enumerate(SIGNALS):
        ax = axes[j]
        groups: dict[str, list[np.ndarray]] = {}
        for t in dec:
            b = np.asarray(dec[t][s]["phase_folded"]["bins"]) * 1e3
            ph = (np.arange(b.size) + 0.5) * 360 / b.size
            ax.plot(ph, b, color="0.6", lw=0.5, alpha=0.5)
            groups.setdefault(joint.get(t, "?"), []).append(b)
        for jn, bs in sorted(groups.items()):
            ax.plot(ph, np.nanmean(bs, axis=0), color=JOINT_COLOURS.get(jn, "k"), lw=2,
                    marker=".")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlim(0, 360)
        ax.set_xticks(np.arange(0, 361, 90))
        ax.set_xlabel("tail-beat phase (deg)")
        ax.set_ylabel("mean residual (mm/s)")
        ax.set_title(f"{LABEL[s]} residual folded over the tail-beat cycle (refit null)")
    handles = [plt.Line2D([], [], color="0.6", lw=0.5, label="one trial")]
    handles += [plt.Line2D([], [], color=c, lw=2, marker=".", label=f"mean of {jn}")
                for jn, c in JOINT_COLOURS.items()]
    fig.legend(handles=handles, loc="outside lower center", ncol=5, fontsize=9)
    return _save(fig, out / "phase_folded.png")


def _t_startup(d: dict) -> float:
    for m in (d.get("where_details") or {}).get("decomposition", {}).values():
        for tr in m.values():
            return float(tr["vx"]["startup_transient"].get("t_startup_s",
                                                           WhereOptions().t_startup_s))
    return WhereOptions().t_startup_s


def fig_wall(d: dict, out: Path) -> str:
    """Residual RMS against the wall distance, overall and within parts of the trial."""
    objs = d["_objects"]
    null = objs["candidates"]["null"]
    edges = np.arange(0.0, 2.01, 0.25)
    t_su = _t_startup(d)
    exps = objs["experiments"]
    dist = np.concatenate([wall_distance(e) for e in exps])
    t = np.concatenate([e.t - e.t[0] for e in exps])
    t_rel = np.concatenate([(e.t - e.t[0]) / max(e.t[-1] - e.t[0], 1e-9) for e in exps])
    parts = [("all samples (time mixed)", np.ones_like(t, bool), "k", "-"),
             (f"start-up (first {t_su:g} s)", t < t_su, "tab:purple", "--"),
             ("middle", (t >= t_su) & (t_rel < 0.75), "tab:green", "--"),
             ("last quarter", (t >= t_su) & (t_rel >= 0.75), "tab:brown", "--")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    for ax, s in zip(axes, SIGNALS, strict=True):
        res = np.concatenate([null.insample_residuals_[e.trial_id][s] for e in exps]) * 1e3
        for lab, m, c, ls in parts:
            rms = []
            for a, b in zip(edges[:-1], edges[1:], strict=True):
                sel = m & (dist >= a) & (dist < b) & np.isfinite(res)
                rms.append(np.sqrt(np.mean(res[sel] ** 2)) if sel.sum() >= 30 else np.nan)
            ax.plot(edges[:-1] + 0.125, rms, marker="o", color=c, ls=ls, label=lab)
        ax.axhline(d["noise_floor"]["pooled"][s] * 1e3, color="0.4", ls=":",
                   label="noise floor")
        ax.set_xlabel("distance of the head to the nearest wall (m)")
        ax.set_ylabel(f"{LABEL[s]} residual RMS, refit null (mm/s)")
        ax.set_title(f"{LABEL[s]}: residual against the wall distance")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=5,
               fontsize=9)
    fig.suptitle("residual against the wall distance, overall and within each part of the "
                 "trial (dashed: equal time)")
    return _save(fig, out / "wall_proximity.png")


def _regime_handles(extra: list | None = None) -> list:
    handles = list(extra or [])
    handles += [plt.Line2D([], [], color=c, marker="o", ls="", label=j)
                for j, c in JOINT_COLOURS.items()]
    handles += [plt.Line2D([], [], color="k", marker=m, ls="", label=lab)
                for m, lab in (("o", "ξ < 40°"), ("^", "ξ ≥ 40°"))]
    return handles


def fig_regime(d: dict, out: Path) -> str:
    w = d["_objects"]["where"]
    dec = w["decomposition"]["refit"]
    exps = d["_objects"]["experiments"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4), layout="constrained")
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
    fig.legend(handles=_regime_handles(), loc="outside lower center", ncol=6, fontsize=9)
    fig.suptitle("residual features across the regime (refit null)")
    return _save(fig, out / "regime_trends.png")


def fig_drift(d: dict, out: Path) -> str | None:
    drift = d["_objects"]["where"]["drift"]
    if not drift:
        return None
    exps = d["_objects"]["experiments"]
    names = list(next(iter(drift.values()))["coefficients"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.2), squeeze=False,
                             layout="constrained")
    pooled = d["null"]["coefficients"]
    for ax, k in zip(axes[0], names, strict=True):
        for e in (e for e in exps if e.trial_id in drift):  # drift: the fitted subset
            c = drift[e.trial_id]["coefficients"][k]
            sd = drift[e.trial_id]["std"].get(k)
            ax.errorbar(e.tail_beat_frequency, c, yerr=sd if sd else None,
                        color=JOINT_COLOURS.get(e.joint, "k"),
                        marker="o" if e.xi_deg < 40 else "^", capsize=2)
        ax.axhline(pooled[k], color="k", ls="--", lw=1)
        ax.set_xlabel("tail-beat frequency (Hz)")
        ax.set_ylabel(f"{k} (dimensionless)")
        ax.set_title(f"{k} fitted on each trial alone")
    fig.legend(handles=_regime_handles([plt.Line2D([], [], color="k", ls="--",
                                                   label="pooled fit")]),
               loc="outside lower center", ncol=7, fontsize=9)
    return _save(fig, out / "coefficient_drift.png")


def fig_ranking(d: dict, out: Path) -> str:
    rk = d["ranking"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), layout="constrained")
    names = [r["effect"] for r in rk]
    vals = [r["heldout_rmse"]["combined"] * 1e3 for r in rk]
    vm = verdict_model(d)
    cols = ["tab:green" if r["effect"] == vm else
            ("0.5" if r["effect"] in ("null", "catch_all") else "tab:blue") for r in rk]
    y = np.arange(len(names))
    axes[0].barh(y, vals, color=cols)
    axes[0].axvline(d["noise_floor"]["pooled"]["combined"] * 1e3, color="k", ls="--")
    axes[0].set_yticks(y, names, fontsize=9)
    axes[0].invert_yaxis()
    axes[0].set_xlabel("held-out RMSE of $V_x$, $V_y$ (mm/s)")
    axes[0].set_title("candidates on held-out trials (leave one out)")
    g = [r["gap_closed"] if r["gap_closed"] is not None and math.isfinite(r["gap_closed"])
         else 0.0 for r in rk]
    axes[1].barh(y, g, color=cols)
    axes[1].set_yticks(y, names, fontsize=9)
    axes[1].invert_yaxis()
    axes[1].set_xlim(min(-0.2, min(g)), 1.05)
    axes[1].axvline(0, color="k", lw=0.5)
    axes[1].set_xlabel("gap closed G (fraction of null − noise floor)")
    axes[1].set_title(f"verdict: {d['verdict']['effect']}")
    handles = [plt.Line2D([], [], color="k", ls="--", label="noise floor"),
               plt.Rectangle((0, 0), 1, 1, color="tab:green",
                             label=f"the verdict's model ({vm})" if vm else "the verdict's model"),
               plt.Rectangle((0, 0), 1, 1, color="tab:blue", label="named candidate"),
               plt.Rectangle((0, 0), 1, 1, color="0.5", label="null / catch-all")]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=9)
    return _save(fig, out / "ranking.png")


def fig_before_after(d: dict, out: Path) -> str:
    """Per-trial RMSE as a dot plot (one row per trial: readable for 3 or 48 trials)."""
    ids = list(d["trials"])
    by = {r["effect"]: r for r in d["ranking"]}
    vm = verdict_model(d)
    fig, ax = plt.subplots(figsize=(8, max(3.0, 0.22 * len(ids) + 1.8)), layout="constrained")
    y = np.arange(len(ids))
    series = [("published", [d["baseline"]["per_trial"][t]["combined"] for t in ids], "0.5",
               "o"),
              ("refit null (held out)",
               [by["null"]["per_trial"][t]["heldout_rmse"]["combined"] for t in ids],
               "tab:blue", "s")]
    if vm in by:
        series.append((f"+ {vm} (held out)",
                       [by[vm]["per_trial"][t]["heldout_rmse"]["combined"] for t in ids],
                       "tab:green", "D"))
    for lab, vals, c, m in series:
        ax.scatter(np.array(vals) * 1e3, y, color=c, marker=m, s=22, label=lab, zorder=3)
    fl = [d["noise_floor"]["per_trial"][t]["combined"] * 1e3 for t in ids]
    ax.scatter(fl, y, color="k", marker="|", s=120, lw=2, label="noise floor", zorder=2)
    ax.set_yticks(y, ids, fontsize=8 if len(ids) > 20 else 9)
    ax.invert_yaxis()
    ax.set_ylim(len(ids) - 0.5, -0.5)
    ax.grid(axis="x", color="0.9")
    ax.set_xscale("log")
    lo = min(min(v) for _, v, _, _ in series) * 1e3
    hi = max(max(v) for _, v, _, _ in series) * 1e3
    ticks = [x for x in (0.5, 1, 1.5, 2, 3, 4, 5, 7, 10, 15, 20, 30, 50, 100)
             if 0.8 * min(lo, min(fl)) <= x <= 1.25 * hi]
    ax.set_xticks(ticks, [f"{x:g}" for x in ticks])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("RMSE of $V_x$, $V_y$ combined (mm/s, log scale)")
    ax.set_title("before / after per trial")
    fig.legend(loc="outside upper center", ncol=len(series) + 1, fontsize=9)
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
