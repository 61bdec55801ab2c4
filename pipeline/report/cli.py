"""``python -m pipeline.report``: validation (table 5) and the Markdown report with figures.

Two steps, each files in / files out:

* ``validate``: simulate every trial that passed with the identified coefficients, write
  ``validation/table5.csv`` + ``.md`` (every trial of the folder: a failed one with its
  ``status`` and no numbers), per-trial series and the model curves of figs 7, 9, 10
  (steady speed and efficiency vs frequency, Ks, xi); exit 0 when some trials failed
  (``python -m pipeline status`` reports them), 2 when none passed or the coefficients
  were fitted on a trial that now fails;
* ``report``: figures 5-10 and ``report.md`` (first the trial status: how many failed,
  each with stage and reason; then data, parameter table like table 4 with std devs,
  identifiability, table 5, figures, headline numbers, warnings), plus the gap section
  when ``gap/report_section.md`` exists.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.identification.experiment import load_experiments
from pipeline.io import (
    PipelineError,
    atomic_write_csv,
    atomic_write_json,
    atomic_write_text,
    os_error_line,
    provenance,
    read_csv,
)
from pipeline.model.paper import (
    PAPER,
    PAPER_BL_PER_S,
    PAPER_MAX_EFFICIENCY_GAIN_AT,
    PAPER_TABLE5_RANGE,
)
from pipeline.model.params import HYDRO_NAMES, FishParams
from pipeline.model.sweep import steady_metrics
from pipeline.report import figures
from pipeline.report.joints import joint_figure, joint_lines, joint_table
from pipeline.report.validation import STATUS_OK, heldout_lines, table5_markdown, validate
from pipeline.robot import folder_params
from pipeline.status import fitted_on_failed, left_out_line

CURVE_FREQUENCIES = tuple(np.round(np.arange(1.2, 3.21, 0.2), 2))
CURVE_XIS = (10.0, 40.0, 70.0)


def _load_params_json(path: Path) -> dict:
    if not path.is_file():
        raise PipelineError(f"{path}: no identified parameters; run `make identify` first")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise PipelineError(f"{path}: not valid JSON ({exc}); rerun `make identify`") from None


def model_curves(
    params: FishParams,
    coefficients: dict[str, float],
    *,
    frequencies: Sequence[float] = CURVE_FREQUENCIES,
    xis: Sequence[float] = CURVE_XIS,
) -> pd.DataFrame:
    """Steady speed and efficiency on frequency x build x xi with the identified model."""
    rows = []
    for j in ("JN1", "JN2", "JN3", "JN4"):
        ks = params.joint(j).ks_gmm_per_deg
        for xi in xis:
            for f in frequencies:
                m = steady_metrics(params, tail_beat_frequency=float(f), ks_gmm_per_deg=ks,
                                   xi_deg=xi, coefficients=coefficients, duration=16.0)
                rows.append({"joint": j, "ks": np.nan if ks is None else ks, "xi_deg": xi,
                             "f_tail": float(f), **m})
    return pd.DataFrame(rows)


def _remove_stale_series(folder: Path, keep: set[str]) -> None:
    """Delete ``series/<id>.csv`` of every trial not validated this time (a trial that
    now fails, or is gone): no figure may be drawn from an old series."""
    if folder.is_dir():
        for p in folder.glob("*.csv"):
            if p.stem not in keep:
                p.unlink(missing_ok=True)


def cmd_validate(args) -> int:
    out = Path(args.out)
    try:
        # the model needs a robot description: the folder's robot's links, CPG and builds
        params = folder_params(args.videos, FishParams.load(args.model_params)
                               if args.model_params else None)  # fmt: skip
        fit = _load_params_json(Path(args.params))
        coefs = params.hydro.check(fit["coefficients"])
        exps, failures = load_experiments(args.states, args.videos)
        if failures:
            print(left_out_line("validate", failures, len(exps) + len(failures), args.videos,
                                Path(args.states).parent), file=sys.stderr)
        if not exps:
            why = "; ".join(str(f) for f in failures) or "no sidecar found"
            raise PipelineError(f"{args.states}: no trial passed ({why})")
        stale = fitted_on_failed(fit.get("experiments", []), failures)
        if stale:
            raise PipelineError(f"{args.params}: {stale}")
    except PipelineError:
        # a table of an earlier run would describe trials that now fail
        for p in (out / "table5.csv", out / "table5.md"):
            p.unlink(missing_ok=True)
        _remove_stale_series(out / "series", set())
        raise
    table, series = validate(exps, coefs, params=params, failures=failures,
                             fitted=fit.get("experiments"))
    prov = provenance([args.params], coefficients=coefs)
    _remove_stale_series(out / "series", set(series))
    for tid, df in series.items():
        atomic_write_csv(out / "series" / f"{tid}.csv", df)
    freqs = [float(v) for v in args.curve_frequencies.split(",")] if args.curve_frequencies \
        else CURVE_FREQUENCIES
    curves = model_curves(params, coefs, frequencies=freqs)
    atomic_write_csv(out / "model_curves.csv", curves, prov)
    atomic_write_text(out / "table5.md", table5_markdown(table))
    atomic_write_json(out / "summary.json", {
        "errors": [str(f) for f in failures], "n_trials": len(table),
        "n_failed": len(failures), "failed": [vars(f) for f in failures], "provenance": prov})
    joints = joint_table(args.states, args.videos, [e.trial_id for e in exps], params)
    atomic_write_csv(out / "joints.csv", joints, prov)
    atomic_write_csv(out / "table5.csv", table, prov)  # last: the Make target
    ok = table[table.status == STATUS_OK]
    failed = f", {len(failures)} failed (listed with their status)" if failures else ""
    print(f"{out / 'table5.csv'}: {len(ok)} trials{failed}; mean ΔVx {ok.dVx.mean():.4f}, "
          f"ΔVy {ok.dVy.mean():.4f} m/s")
    # a failed trial is the status command's to report (make all ends with it): the
    # table is complete for the trials that passed
    return 0


def _pick(table: pd.DataFrame, joint: str, omega: float, xi: float, role: str | None = None):
    sub = table if role is None else table[table.role == role]
    if not len(sub):
        return None
    score = ((sub.joint != joint) * 10 + (sub.omega - omega).abs() / 2
             + (sub.xi_deg - xi).abs() / 30)
    return sub.loc[score.idxmin()]


def headline_numbers(table: pd.DataFrame, curves: pd.DataFrame, body_length: float) -> dict:
    """The abstract's numbers from the measured trials and from the identified model."""
    out: dict = {}
    comp = table[table.joint != "JN4"]
    rigid = table[table.joint == "JN4"]
    if len(comp):
        best = comp.loc[comp.steady_speed_measured.idxmax()]
        out["measured_max_speed"] = {
            "m_per_s": float(best.steady_speed_measured),
            "bl_per_s": float(best.steady_speed_measured / body_length),
            "build": f"{best.joint}, omega = {best.omega:g}, xi = {best.xi_deg:g}"}
    if len(rigid):
        bestr = rigid.loc[rigid.steady_speed_measured.idxmax()]
        out["measured_max_speed_rigid"] = {
            "m_per_s": float(bestr.steady_speed_measured),
            "bl_per_s": float(bestr.steady_speed_measured / body_length),
            "build": f"JN4, omega = {bestr.omega:g}, xi = {bestr.xi_deg:g}"}
    if len(comp) and len(rigid):
        out["measured_speed_gain_bl_per_s"] = (
            out["measured_max_speed"]["bl_per_s"] - out["measured_max_speed_rigid"]["bl_per_s"])
    cv = curves.dropna(subset=["efficiency"])
    gains = []
    for (xi, f), g in cv.groupby(["xi_deg", "f_tail"]):
        r = g[g.joint == "JN4"]
        if not len(r):
            continue
        for _, row in g[g.joint != "JN4"].iterrows():
            gains.append((100 * (row.efficiency / r.efficiency.iloc[0] - 1), row.joint, xi, f))
    if gains:
        gain, j, xi, f = max(gains)
        out["model_max_efficiency_gain"] = {"percent": float(gain), "joint": j,
                                            "xi_deg": float(xi), "f_tail": float(f)}
    top = cv[cv.f_tail == cv.f_tail[cv.f_tail <= 2.3].max()] if len(cv) else cv
    if len(top):
        b = top[top.joint != "JN4"].sort_values("steady_speed").iloc[-1]
        r = top[(top.joint == "JN4") & np.isclose(top.xi_deg, b.xi_deg)].iloc[0]
        out["model_max_speed_near_2_2hz"] = {
            "m_per_s": float(b.steady_speed), "bl_per_s": float(b.steady_speed / body_length),
            "build": f"{b.joint}, f = {b.f_tail:g} Hz, xi = {b.xi_deg:g}",
            "rigid_m_per_s": float(r.steady_speed),
            "gain_bl_per_s": float((b.steady_speed - r.steady_speed) / body_length)}
    return out


def _fmt(v, nd=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{nd}g}"


def status_section(table: pd.DataFrame) -> list[str]:
    """The report's first section: how many trials failed, each with its stage and reason."""
    failed = table[table.status != STATUS_OK]
    n, k = len(table), len(failed)
    lines = ["## Trial status", ""]
    if not k:
        return lines + [f"All {n} trials passed (tracking, estimation, experiment checks).", ""]
    lines += [f"**{k} of {n} trials failed**; everything below uses the other {n - k}. "
              "Fix each as its reason says, then rerun `make all`.", ""]
    for _, r in failed.iterrows():
        _, stage, reason = (str(r.status).split(":", 2) + ["", ""])[:3]
        role = f" ({r.role})" if isinstance(r.role, str) else ""
        lines.append(f"- `{r.trial_id}`{role} failed at **{stage.strip()}**: {reason.strip()}")
    return lines + [""]


def _load_table(vdir: Path) -> pd.DataFrame:
    tpath = vdir / "table5.csv"
    if not tpath.is_file():
        raise PipelineError(f"{tpath}: no validation table; run `make validate` first")
    table = read_csv(tpath)
    if "status" not in table:  # a table from before the column existed: every row passed
        table["status"] = STATUS_OK
    table["status"] = table.status.fillna(STATUS_OK).astype(str)
    return table


def cmd_report(args) -> int:
    try:
        return _report(args)
    except BaseException:
        # the report of an earlier run would describe results that are no longer there
        with contextlib.suppress(OSError):
            Path(args.out).unlink(missing_ok=True)
        raise


#: figs 5, 6, 8: identification trial, JN1 w22 xi10, JN2 w20 xi70 (or the nearest)
SERIES_FIGURES = (("fig5", "JN1", 28, 70, "identification", "Fig. 5: identification trial"),
                  ("fig6", "JN1", 22, 10, "validation", "Fig. 6: validation"),
                  ("fig8", "JN2", 20, 70, "validation", "Fig. 8: validation"))


def _figures(table: pd.DataFrame, curves: pd.DataFrame, vdir: Path, fdir: Path) -> dict:
    """Figures 5-10 and the table-5 overview from the trials that passed."""
    figs = {}
    for key, j, w, xi, role, title in SERIES_FIGURES:
        row = _pick(table, j, w, xi, role)
        if row is None:
            (fdir / f"{key}.png").unlink(missing_ok=True)  # of a trial that now fails
            continue
        s = read_csv(vdir / "series" / f"{row.trial_id}.csv")
        fig = figures.time_series(
            s, title=f"{title} — {row.trial_id}, f = {row.f_tail:.2f} Hz "
                     f"(ΔVx {row.dVx:.3f}, ΔVy {row.dVy:.3f} m/s)")
        figs[key] = figures.save(fig, fdir / f"{key}.png")
    figs["fig7"] = figures.save(figures.steady_speed_vs_frequency(
        table, curves, joints=["JN1"], title="Fig. 7: JN1 steady speed vs tail-beat frequency"),
        fdir / "fig7.png")
    figs["fig9"] = figures.save(figures.steady_speed_vs_frequency(
        table, curves, joints=["JN1", "JN2", "JN3", "JN4"],
        title="Fig. 9: steady speed vs tail-beat frequency, JN1–JN4"), fdir / "fig9.png")
    figs["fig10"] = figures.save(figures.efficiency_map(curves), fdir / "fig10.png")
    figs["table5"] = figures.save(figures.rmse_overview(table), fdir / "table5_rmse.png")
    return figs


def _warnings(fit: dict, table: pd.DataFrame) -> list[str]:
    warnings = []
    if not fit.get("converged", False):
        warnings.append(f"the identification did NOT converge: {fit.get('message')}")
    for w in fit.get("identifiability", {}).get("warnings", []):
        warnings.append(w)
    for w in fit.get("messages", []):
        warnings.append(w)
    diverged = table.diverged.astype(str).str.lower().eq("true").to_numpy()
    if diverged.any():
        warnings.append(f"simulation diverged for {', '.join(table.trial_id[diverged])}")
    return warnings


def _coefficient_lines(fit: dict, params: FishParams) -> list[str]:
    """Table 4 (bounds, start, fit, std devs, paper value, notes), the bootstrap intervals,
    flat directions and correlated pairs."""
    ident = fit.get("identifiability", {})
    lines = ["## Identified hydrodynamic coefficients (like table 4)", "",
             "Std devs are local (Jacobian at the solution), the second column corrected for "
             "residual autocorrelation; '—' = at a bound or not free; 'identifiable' = the "
             "data pin it to ±10 % at about 95 % (corrected std ≤ 5 % of the value).", "",
             "| coefficient | λl | λu | λ0 (start) | λ* (this fit) | std | std (corr.) | "
             "paper λ* | note |", "|---|---|---|---|---|---|---|---|---|"]
    paper = params.hydro.values("identified")
    for n in HYDRO_NAMES:
        lo, hi = fit["bounds"].get(n, (params.hydro.coefficients[n].lower,
                                       params.hydro.coefficients[n].upper))
        note = [label for key, label in (("at_lower_bound", "at lower bound"),
                                         ("at_upper_bound", "at upper bound"),
                                         ("dead", "dead"), ("identifiable", "identifiable"))
                if n in ident.get(key, [])]
        if n not in fit.get("free", []):
            note.append("fixed")
        lines.append(
            f"| {n} | {_fmt(lo)} | {_fmt(hi)} | {_fmt(fit['start'].get(n))} | "
            f"{_fmt(fit['coefficients'][n])} | {_fmt(fit['std'].get(n))} | "
            f"{_fmt(fit['std_autocorrelation_corrected'].get(n))} | {_fmt(paper[n])} | "
            f"{', '.join(note)} |")
    lines += [""]
    boot = fit.get("bootstrap")
    if boot:
        pct = 100 * boot["level"]
        lines += [f"Bootstrap ({boot['label']}; {boot['n_replicates']} replicates, "
                  f"{boot['n_failed']} failed): {pct:.0f} % intervals", "",
                  "| coefficient | λ* | interval | bootstrap std | replicates at a bound |",
                  "|---|---|---|---|---|"]
        for n, (a, b) in boot["interval"].items():
            lines.append(f"| {n} | {_fmt(fit['coefficients'].get(n))} | [{_fmt(a)}, {_fmt(b)}] | "
                         f"{_fmt(boot['std'].get(n))} | "
                         f"{100 * boot['at_bound_fraction'].get(n, float('nan')):.0f} % |")
        lines += [""]
    if ident.get("flat_directions"):
        lines += ["Flat directions (the data cannot fix these combinations):", ""]
        lines += [f"- {d['combination']} (σ/σmax = {d['singular_value_ratio']:.1e})"
                  for d in ident["flat_directions"]]
        lines += [""]
    if ident.get("high_correlation_pairs"):
        lines += ["Highly correlated pairs: " + ", ".join(
            f"{p['pair'][0]}–{p['pair'][1]} ({p['corr']:+.3f})"
            for p in ident["high_correlation_pairs"]), ""]
    return lines


def _headline_lines(heads: dict) -> list[str]:
    lines = ["## Headline numbers (as the abstract states them)", ""]
    ms = heads.get("measured_max_speed")
    if ms:
        lines.append(f"- max steady speed, compliant (measured): {ms['m_per_s']:.3f} m/s = "
                     f"{ms['bl_per_s']:.2f} BL/s ({ms['build']}); paper "
                     f"{PAPER['max_speed_compliant']:g} m/s, "
                     f"{PAPER_BL_PER_S['max_speed_compliant']:.2f} BL/s")
    mr = heads.get("measured_max_speed_rigid")
    if mr:
        lines.append(f"- max steady speed, rigid (measured): {mr['m_per_s']:.3f} m/s = "
                     f"{mr['bl_per_s']:.2f} BL/s ({mr['build']}); paper "
                     f"{PAPER['max_speed_rigid']:g} m/s, "
                     f"{PAPER_BL_PER_S['max_speed_rigid']:.2f} BL/s")
    if "measured_speed_gain_bl_per_s" in heads:
        lines.append(f"- speed gain of compliance (measured): "
                     f"{heads['measured_speed_gain_bl_per_s']:.2f} BL/s; "
                     f"paper {PAPER['speed_gain_bl_per_s']:.2f} BL/s")
    mm = heads.get("model_max_speed_near_2_2hz")
    if mm:
        lines.append(f"- model at ≈2.2 Hz: compliant {mm['m_per_s']:.3f} m/s ({mm['build']}), "
                     f"rigid {mm['rigid_m_per_s']:.3f} m/s, gain {mm['gain_bl_per_s']:.2f} BL/s")
    ge = heads.get("model_max_efficiency_gain")
    if ge:
        lines.append(f"- max efficiency improvement of compliance (model): "
                     f"{ge['percent']:.0f} % at {ge['joint']}, ξ = {ge['xi_deg']:g}°, "
                     f"f = {ge['f_tail']:.1f} Hz; paper {PAPER['max_efficiency_gain_pct']:.0f} % "
                     f"({PAPER_MAX_EFFICIENCY_GAIN_AT})")
    return lines


def _joint_section(vdir: Path, fdir: Path) -> list[str]:
    """The measured joint motion's section and figure (from validation/joints.csv)."""
    path = vdir / "joints.csv"
    table = read_csv(path) if path.is_file() else pd.DataFrame()
    name = None
    if not table.empty:
        name = figures.save(joint_figure(table), fdir / "joints.png").name
    return joint_lines(table, name)


def _report(args) -> int:
    params = folder_params(args.videos, FishParams.load(args.model_params)
                           if args.model_params else None)  # fmt: skip
    vdir, fdir = Path(args.validation), Path(args.figures)
    fit = _load_params_json(Path(args.params))
    full = _load_table(vdir)
    table = full[full.status == STATUS_OK].reset_index(drop=True)
    if not len(table):
        raise PipelineError(f"{vdir / 'table5.csv'}: no trial passed; see its status column")
    curves = read_csv(vdir / "model_curves.csv")
    figs = _figures(table, curves, vdir, fdir)
    heads = headline_numbers(table, curves, params.body.body_length)
    lines = ["# Robotic-fish pipeline report", ""]
    lines += status_section(full)  # first: which trials failed, and why
    lines += ["## Data", "",
              f"- video folder: `{args.videos}`; {len(table)} of {len(full)} trials passed",
              f"- identification on: {', '.join(fit.get('experiments', []))}; "
              f"outputs {', '.join(fit.get('outputs', []))}",
              f"- fit: {'converged' if fit.get('converged') else '**NOT converged**'} "
              f"({fit.get('message')}), cost {_fmt(fit.get('cost'))}, "
              f"{fit.get('n_samples')} samples, {fit.get('n_simulations')} simulations, "
              f"{_fmt(fit.get('seconds'), 3)} s", *heldout_lines(fit), ""]
    lines += _coefficient_lines(fit, params)
    lines += ["## Table 5: model vs experiment (eq. 18)", "",
              f"Paper: ΔVx, ΔVy between {PAPER_TABLE5_RANGE[0]} and {PAPER_TABLE5_RANGE[1]} "
              "m/s. Measurement noise (Kalman std) of this data: "
              f"{table.noise_Vx.mean():.4f} m/s (Vx), {table.noise_Vy.mean():.4f} m/s (Vy).", ""]
    lines += [table5_markdown(full), f"![table 5](figures/{figs['table5'].name})", ""]
    lines += ["## Figures", ""]
    for key in ("fig5", "fig6", "fig8", "fig7", "fig9", "fig10"):
        if key in figs:
            lines += [f"![{key}](figures/{figs[key].name})", ""]
    lines += _headline_lines(heads)
    lines += _joint_section(vdir, fdir)
    lines += ["", "## Warnings", ""]
    lines += [f"- {w}" for w in _warnings(fit, table)] or ["- none"]
    gap = Path(args.gap_section) if args.gap_section else None
    if gap is not None and gap.is_file():
        lines += ["", gap.read_text()]
    atomic_write_json(vdir.parent / "validation" / "headline.json", heads)
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    print(f"wrote {args.out} with {len(figs)} figures")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m pipeline.report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    v = sub.add_parser("validate", help="table 5 and model curves")
    v.add_argument("--states", default="results/states")
    v.add_argument("--videos", default="videos")
    v.add_argument("--params", default="results/identification/params.json")
    v.add_argument("--model-params", default=None, help="model parameter file (JSON/YAML)")
    v.add_argument("--out", default="results/validation")
    v.add_argument("--curve-frequencies", default=None,
                   help="comma list of Hz for the model curves (default 1.2..3.2 step 0.2)")
    r = sub.add_parser("report", help="figures and report.md")
    r.add_argument("--validation", default="results/validation")
    r.add_argument("--params", default="results/identification/params.json")
    r.add_argument("--videos", default="videos")
    r.add_argument("--model-params", default=None)
    r.add_argument("--figures", default="results/figures")
    r.add_argument("--gap-section", default="results/gap/report_section.md")
    r.add_argument("--out", default="results/report.md")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return cmd_validate(args) if args.command == "validate" else cmd_report(args)
    except (PipelineError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # read-only folder, disk full: the file and what to do
        print(f"error: {os_error_line(exc)}", file=sys.stderr)
        return 1
