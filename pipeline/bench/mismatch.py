"""Model-form mismatch benchmark of the identification -> key ``mismatch`` of the gap bench.

The virtual tank simulates a folder's trials with other :class:`ModelConventions` than
the analysis assumes (each documented alternative, and variations no convention of the
paper covers: the CPG's start from rest, where the drag acts, how added mass is shared
between links), with the table-4 coefficients; the pipeline then identifies with its
defaults.  The question is what a small model-form difference does to the fitted
coefficients and to the model's predictions of trials it was not fitted on.

Per case (state-space route: truth + the measurement-error model's errors, no video):

* ``truth_heldout_dv``: ΔV of the model with the TRUE coefficients on the held-out
  trials (the model-form error alone, what no fit can remove);
* per fit (``paper``: the paper's single trial v2,6 from t = 0 with the measured start
  heading, as before; ``default``: the stage's defaults), the fitted coefficients, their
  errors against the truth, the held-out ΔV and its ratio to the truth's
  (``heldout_over_truth``, goal <= 1.5), the fit's own held-out over in-sample check,
  and whether every coefficient it calls identifiable is within 25 % of the truth.

ΔV of a trial is sqrt((ΔVx^2 + ΔVy^2) / 2) (eq. 18 on Vx and Vy, as the validation
stage computes it); a set's ΔV is the mean over its trials.  The held-out set is the
same for both fits: the folder's trials outside the default selection (which holds the
paper's trial).

``--video`` adds :func:`run_video`: one rendered folder (``other_implementation``, 6 trials
of 8 s at 640x512, 3 fitted, 3 held out) through ``pipeline.vision`` and
``pipeline.estimation``, and its state-space twin (the same trials' truth + drawn errors):
key ``video_route``, to see where the measurement chain changes the picture.

Each case's folder is also diagnosed blind by the gap stage with the default fit's
coefficients (:mod:`pipeline.bench.mismatch_gap`): key ``gap`` per case and in the
summary -- detected where the published model misses by more than twice the noise
floor, and the report's leading "where" feature against the true model-form
difference's.  The states carry the tracker's typical gait-locked lines
(``--no-lines``: smooth noise alone).

``python -m pipeline.bench.mismatch --out DIR`` writes ``DIR/mismatch.json``; ``run()``
returns the same dict (without the video route) for ``results/bench/gap.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.bench import mismatch_gap
from pipeline.io import atomic_write_csv, atomic_write_json, provenance, read_csv

#: the mismatch cases: name -> ModelConventions values the truth is simulated with
CASES: dict[str, dict[str, Any]] = {
    "none": {},  # the control: the analysis' own conventions
    "added_mass_double": {"added_mass": "double"},
    "cpg_coupling_paper": {"cpg_coupling": "paper"},
    "inertia_about_joint": {"inertia_about": "joint"},
    "springs_per_joint_1": {"springs_per_joint": 1},
    "frequency_ratio_plus10": {"omega_to_frequency_ratio": 1.1 / (4.0 * math.pi)},
    "cpg_start_ramp": {"cpg_start": "ramp"},
    "cpg_start_fraction_0p2": {"cpg_start_fraction": 0.2},
    "drag_point_midpoint": {"drag_point": "midpoint"},
    "added_mass_by_area": {"added_mass_split": "by_area"},
    # "an implementation of the same paper that differs in small ways" (issue 22):
    # a soft start and the other reading of table 3's inertias
    "other_implementation": {"cpg_start": "ramp", "inertia_about": "joint"},
}
#: JN1-JN4 x omega 18, 22, 28 x xi 10, 70 (the issue's 24-trial folder)
FULL_PICKS = tuple((j, w, x) for j in ("JN1", "JN2", "JN3", "JN4") for x in (10, 70)
                   for w in (18, 22, 28))
QUICK_PICKS = (("JN1", 28, 70), ("JN2", 22, 10), ("JN3", 18, 70), ("JN4", 28, 10),
               ("JN1", 18, 10), ("JN3", 28, 10), ("JN2", 18, 70), ("JN4", 22, 70))
DURATION_S = 10.0
GOALS = {"heldout_over_truth": 1.5, "identifiable_rel_error": 0.25}
#: the fits compared: the paper's single trial from t = 0, the stage's defaults, and
#: the defaults with the table-4 prior (width 0.5 in log c)
FITS = ("paper", "default", "prior")


def make_states(folder: Path, conventions: dict[str, Any], picks=FULL_PICKS, *,
                duration: float = DURATION_S, seed: int = 0, error_model=None) -> Path:
    """Truth simulated with ``conventions``, sidecars and state-space states in ``folder``.

    Returns the states folder (``folder/states``); the sidecars are in ``folder``.
    """
    from pipeline.model.params import FishParams, ModelConventions
    from pipeline.synth.generate import RenderSettings, make_folder
    from pipeline.synth.measurement import states_from_truth
    from pipeline.synth.trials import TrialSpec, trial_id

    specs = [TrialSpec(trial_id=trial_id(j, w, x), joint=j, omega=float(w), xi_deg=float(x),
                       seed=seed * 100003 + 31 * k + 5,
                       look="dark_on_light" if k % 2 == 0 else "colour_on_blue")
             for k, (j, w, x) in enumerate(picks)]
    params = FishParams(conventions=ModelConventions(**conventions))
    make_folder(specs, folder, settings=RenderSettings(), params=params, workers=1,
                render=False, progress=False, max_duration_s=duration)
    states = folder / "states"
    for k, s in enumerate(specs):
        truth = read_csv(folder / "truth" / f"{s.trial_id}.csv")
        st = states_from_truth(truth, model=error_model, seed=s.seed + 17 * k)
        atomic_write_csv(states / f"{s.trial_id}.csv", st)
    return states


def _dv_mean(experiments, coefficients) -> dict[str, float]:
    from pipeline.identification.heldout import trial_dv

    rows = [trial_dv(e, coefficients) for e in experiments]
    return {k: float(np.mean([r[k] for r in rows])) for k in ("dVx", "dVy", "dV")}


def _fit_summary(est, ident, heldout, truth: dict[str, float], truth_dv: dict[str, float],
                 seconds: float) -> dict[str, Any]:
    from pipeline.identification.heldout import heldout_check

    coefs = est.coefficients_
    rel = {k: abs(coefs[k] - truth[k]) / truth[k] for k in est.free}
    ident_names = [k for k in est.report_["identifiable"] if k in truth]
    dv = _dv_mean(heldout, coefs)
    check = heldout_check(ident, heldout, coefs, free=est.free)
    return {
        "trials": [e.trial_id for e in ident],
        "coefficients": coefs,
        "coef_rel_error": rel,
        "identifiable": ident_names,
        "identifiable_within_25pct": bool(all(rel[k] <= GOALS["identifiable_rel_error"]
                                              for k in ident_names)),
        "identifiable_rel_error_max": max((rel[k] for k in ident_names), default=None),
        "heldout_dv": dv,
        "heldout_over_truth": dv["dV"] / truth_dv["dV"] if truth_dv["dV"] > 0 else None,
        "heldout_over_truth_vx": dv["dVx"] / truth_dv["dVx"] if truth_dv["dVx"] > 0 else None,
        "check_ratio": check["ratio"],
        "check_warns": check["warning"] is not None,
        "at_bound": est.report_["at_lower_bound"] + est.report_["at_upper_bound"],
        "seconds": seconds,
    }


def evaluate(states: Path, videos: Path, *, max_nfev: int = 40,
             trials: dict[str, Any] | None = None, fit: dict[str, Any] | None = None,
             fits: Sequence[str] = FITS) -> dict[str, Any]:
    """Fit a folder's states the paper's way and the default way (blind), then score."""
    from pipeline.identification import GreyBoxIdentifier, load_experiments, select_identification
    from pipeline.identification.options import (
        FitOptions,
        ParallelOptions,
        StageFitOptions,
        TrialOptions,
    )
    from pipeline.model.params import FishParams

    exps, errors = load_experiments(states, videos)
    truth = FishParams().hydro.values("identified")
    t_opts = TrialOptions(**(trials or {}))
    ident, heldout = select_identification(exps, selection=t_opts.selection,
                                           max_trials=t_opts.max_trials)
    paper_ident, _ = select_identification(exps, selection="paper")
    truth_dv = _dv_mean(heldout, truth)
    out: dict[str, Any] = {"n_trials": len(exps), "errors": [str(e) for e in errors],
                           "truth_heldout_dv": truth_dv,
                           "truth_in_sample_dv": _dv_mean(ident, truth),
                           "heldout_trials": [e.trial_id for e in heldout]}
    options = {"paper": (FitOptions(initial_heading="measured", startup="none",
                                    max_nfev=max_nfev), paper_ident),
               "default": (StageFitOptions(max_nfev=max_nfev, **(fit or {})), ident),
               "prior": (StageFitOptions(max_nfev=max_nfev, prior="table4", **(fit or {})),
                         ident)}
    for name in fits:
        opts, chosen = options[name]
        t1 = time.perf_counter()
        est = GreyBoxIdentifier(opts, parallel=ParallelOptions(workers=1)).fit(chosen)
        out[name] = _fit_summary(est, chosen, heldout, truth, truth_dv,
                                 time.perf_counter() - t1)
    return out


def _error_model(lines: bool):
    """The state-space route's measurement errors: typical noise, with the tracker's
    typical gait-locked lines unless ``lines`` is False."""
    from pipeline.synth.measurement import TYPICAL_LINES_MM_S, MeasurementErrorModel

    return MeasurementErrorModel(harmonic_lines_mm_s=TYPICAL_LINES_MM_S if lines else None)


def run_case(job: dict[str, Any]) -> dict[str, Any]:
    """Build one case's state-space folder and :func:`evaluate` it."""
    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="mismatch_", dir=job.get("tmp")))
    try:
        model = _error_model(job.get("lines", True))
        states = make_states(work, job["conventions"], job["picks"], duration=job["duration"],
                             seed=job.get("seed", 0), error_model=model)
        out = {"case": job["name"], "conventions": job["conventions"],
               **evaluate(states, work, max_nfev=job["max_nfev"], trials=job.get("trials"),
                          fit=job.get("fit"), fits=job.get("fits", FITS))}
        if job.get("gap") and "default" in out:
            from pipeline.bench.mismatch_gap import diagnose_case

            fit = out["default"]
            out["gap"] = diagnose_case(states, work, fit["coefficients"],
                                       fit["identifiable"], error_model=model)
        out["seconds"] = time.perf_counter() - t0
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


#: the video route's folder: 6 trials of 8 s at 640x512, 3 fitted and 3 held out
VIDEO_PICKS = QUICK_PICKS[:6]
VIDEO_DURATION_S = 8.0
VIDEO_MAX_TRIALS = 3


def run_video(case: str = "other_implementation", *, tmp: str | None = None,
              max_nfev: int = 40, workers: int = 2, gap: bool = True) -> dict[str, Any]:
    """One rendered-video mismatch folder through vision + estimation, and its
    state-space twin (the same trials, truth + drawn errors), both :func:`evaluate`-d.

    With ``gap`` each is also diagnosed blind (:func:`mismatch_gap.diagnose_case`): the
    video folder with the measurement floor of its own calibration pass, as ``make gap``
    runs it; the twin with its drawn lines' allowance.
    """
    from pipeline.bench.mismatch_gap import diagnose_case
    from pipeline.gap.bench import video_states  # the gap bench's video route
    from pipeline.gap.measurement_floor import measurement_floor
    from pipeline.model.params import FishParams, ModelConventions
    from pipeline.synth.generate import RenderSettings, make_folder
    from pipeline.synth.trials import TrialSpec, session_seed, trial_id

    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="mismatch_video_", dir=tmp))
    try:
        specs = [TrialSpec(trial_id=trial_id(j, w, x), joint=j, omega=float(w),
                           xi_deg=float(x), seed=31 * k + 5,
                           look="dark_on_light" if k % 2 == 0 else "colour_on_blue",
                           scene_seed=session_seed(0, j))
                 for k, (j, w, x) in enumerate(VIDEO_PICKS)]
        params = FishParams(conventions=ModelConventions(**CASES[case]))
        video = work / "video"
        make_folder(specs, video, settings=RenderSettings(width=640, height=512),
                    params=params, workers=workers, render=True, progress=False,
                    max_duration_s=VIDEO_DURATION_S)
        trials = {"max_trials": VIDEO_MAX_TRIALS}
        video_st = video_states(video)
        out = {"case": case, "conventions": CASES[case],
               "video": evaluate(video_st, video, max_nfev=max_nfev, trials=trials)}
        # the same trials (same seeds: same frequency scatter and start) without video
        twin = work / "twin"
        model = _error_model(True)
        states = make_states(twin, CASES[case], VIDEO_PICKS, duration=VIDEO_DURATION_S,
                             error_model=model)
        out["state_space_twin"] = evaluate(states, twin, max_nfev=max_nfev, trials=trials)
        if gap:
            floor = measurement_floor(video, workers=workers)
            for key, st, folder, kw in (("video", video_st, video, {"measurement_lines": floor}),
                                        ("state_space_twin", states, twin,
                                         {"error_model": model})):
                fit = out[key]["default"]
                out[key]["gap"] = diagnose_case(st, folder, fit["coefficients"],
                                                fit["identifiable"], **kw)
        out["seconds"] = time.perf_counter() - t0
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


def score(cases: list[dict[str, Any]]) -> dict[str, Any]:
    """Figures over the cases: fraction meeting each goal, per fit."""
    out: dict[str, Any] = {}
    for fit in FITS:
        got = [c[fit] for c in cases if fit in c]
        if not got:
            continue
        ratios = [g["heldout_over_truth"] for g in got if g["heldout_over_truth"] is not None]
        out[fit] = {
            "heldout_over_truth_median": float(np.median(ratios)) if ratios else None,
            "heldout_over_truth_max": float(np.max(ratios)) if ratios else None,
            "heldout_goal_met": float(np.mean([r <= GOALS["heldout_over_truth"]
                                               for r in ratios])) if ratios else None,
            "identifiable_within_25pct": float(np.mean([g["identifiable_within_25pct"]
                                                        for g in got])),
        }
    return out


def run(*, quick: bool = False, cases: Sequence[str] | None = None, workers: int = 2,
        max_nfev: int = 40, tmp: str | None = None,
        fits: Sequence[str] | None = None, gap: bool = True,
        lines: bool = True, partial: Path | None = None) -> dict[str, Any]:
    """All cases (state-space route); the dict for ``results/bench/gap.json['mismatch']``."""
    names = list(cases or CASES)
    unknown = sorted(set(names) - set(CASES))
    if unknown:
        raise ValueError(f"unknown case(s) {unknown}; known: {sorted(CASES)}")
    picks = QUICK_PICKS if quick else FULL_PICKS
    jobs = [{"name": n, "conventions": CASES[n], "picks": picks, "max_nfev": max_nfev,
             "fits": fits or FITS, "gap": gap, "lines": lines,
             "duration": 6.0 if quick else DURATION_S, "tmp": tmp} for n in names]
    t0 = time.perf_counter()
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(run_case, jobs))
    else:
        results = []
        for j in jobs:
            results.append(run_case(j))
            if partial is not None:  # the cases so far, for a long run read before its end
                atomic_write_json(partial, {"complete": False, "score": score(results),
                                            "gap": mismatch_gap.score(results) if gap else None,
                                            "cases": {r["case"]: r for r in results}})
    return {"route": "state_space", "goals": GOALS, "n_trials_per_folder": len(picks),
            "duration_s": jobs[0]["duration"] if jobs else None,
            "cases": {r["case"]: r for r in results}, "score": score(results),
            "gap": mismatch_gap.score(results) if gap else None,
            "measurement_lines": lines,
            "seconds": time.perf_counter() - t0,
            "provenance": provenance(quick=quick, cases=names, max_nfev=max_nfev)}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.mismatch",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/bench", help="folder of mismatch.json")
    ap.add_argument("--quick", action="store_true", help="8 trials of 6 s per folder")
    ap.add_argument("--cases", nargs="*", default=None, choices=sorted(CASES))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-nfev", type=int, default=40)
    ap.add_argument("--into", default=None, metavar="GAP_JSON",
                    help="also put the figures under key 'mismatch' of this JSON (the gap "
                         "benchmark's results/bench/gap.json)")
    ap.add_argument("--fits", nargs="+", default=list(FITS), choices=list(FITS),
                    help="the identifications compared (default: all)")
    ap.add_argument("--no-gap", action="store_true",
                    help="identification figures only (no gap diagnosis per case)")
    ap.add_argument("--no-lines", action="store_true",
                    help="states without the measurement's gait-locked lines")
    ap.add_argument("--video", action="store_true",
                    help="also render one mismatch folder (other_implementation, 6 trials of "
                         "8 s, 640x512) through vision + estimation, with its state-space twin")
    args = ap.parse_args(argv)
    res = run(quick=args.quick, cases=args.cases, workers=args.workers,
              max_nfev=args.max_nfev, gap=not args.no_gap, lines=not args.no_lines,
              fits=args.fits, partial=Path(args.out) / "mismatch.partial.json")
    if args.video:
        res["video_route"] = run_video(max_nfev=args.max_nfev, workers=args.workers,
                                       gap=not args.no_gap)
    atomic_write_json(Path(args.out) / "mismatch.json", res)
    if args.into:
        into = Path(args.into)
        doc = json.loads(into.read_text()) if into.is_file() else {}
        doc["mismatch"] = res
        atomic_write_json(into, doc)
    print({k: v for k, v in res["score"].items()})
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
