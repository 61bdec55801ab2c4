"""Truth-recovery benchmark of the identification -> ``results/bench/identification.json``.

Runs on the states the whole pipeline produced from virtual-tank *video* (made with the
table-4 coefficients and no effect): ``RESULTS/states`` of ``make all``.

Keys: ``coef_rel_error`` per coefficient (goal <= 0.10 for every coefficient the fit
calls identifiable), ``validation_rmse_over_noise_floor`` (mean over validation trials of
the model's RMSE of Vx, Vy divided by the RMS error of the states against truth, i.e. the
measurement's own error; goal <= 1.5), ``fit_seconds_one_trial`` (goal <= 20) and
``fit_seconds_12_trials`` (JN1 x six omegas x two xi, 2 processes; goal <= 120);
``bootstrap_one_trial``: block-bootstrap intervals of the single-trial fit and whether
each covers the true value (no goal: it shows how honest the intervals are).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.identification import GreyBoxIdentifier, load_experiments, select_identification
from pipeline.identification.bootstrap import bootstrap
from pipeline.identification.options import BootstrapOptions, FitOptions, ParallelOptions
from pipeline.io import atomic_write_json, provenance
from pipeline.model.params import FishParams
from pipeline.report.validation import validate

GOALS = {"coef_rel_error_max_identifiable": 0.10, "validation_rmse_over_noise_floor": 1.5,
         "fit_seconds_one_trial": 20.0, "fit_seconds_12_trials": 120.0}


def _rmse_over_floor(videos: Path, experiments: list, coefficients: dict) -> list[float]:
    """Model RMSE of Vx, Vy per trial over the measurement's own RMS error (vs truth)."""
    table, _ = validate(experiments, coefficients)
    ratios = []
    for e in experiments:
        tr = pd.read_csv(videos / "truth" / f"{e.trial_id}.csv", comment="#")
        row = table[table.trial_id == e.trial_id].iloc[0]
        for o, col in (("vx", "dVx"), ("vy", "dVy")):
            meas_err = np.interp(e.t, tr.t, tr[o]) - e.outputs[o]
            floor = float(np.sqrt(np.mean(meas_err**2)))
            ratios.append(row[col] / floor)
    return ratios


def run(videos: Path, results: Path, *, n_bootstrap: int = 20) -> dict:
    truth_coefs = FishParams().hydro.values("identified")
    exps, errors = load_experiments(results / "states", videos)
    if not exps:
        raise SystemExit(f"{results / 'states'}: no states; run `make all` first")
    ident, valid = select_identification(exps)
    # warm-up: JIT compile outside the timed fit
    GreyBoxIdentifier(FitOptions(free=("cd3",), max_nfev=1)).fit(ident)
    t0 = time.perf_counter()
    est = GreyBoxIdentifier().fit(ident)
    t_one = time.perf_counter() - t0
    rel = {k: abs(v - truth_coefs[k]) / abs(truth_coefs[k]) for k, v in est.coef_.items()
           if k in truth_coefs}
    identifiable = [k for k in est.report_["identifiable"] if k in truth_coefs]
    # bootstrap of the single-trial fit: do its intervals cover the truth?
    t0 = time.perf_counter()
    boot = bootstrap(est, ident, BootstrapOptions(replicates=n_bootstrap),
                     parallel=ParallelOptions(workers=2))
    t_boot = time.perf_counter() - t0
    # a relative tolerance: a true value on a bound (cIa, the frictions) must count as
    # covered by an interval that starts at that bound up to round-off
    tol = 1e-9
    covers = {k: bool(lo - tol * abs(truth_coefs[k]) <= truth_coefs[k]
                      <= hi + tol * abs(truth_coefs[k]))
              for k, (lo, hi) in boot.interval.items()}
    ratios = _rmse_over_floor(videos, valid, est.coefficients_)
    jn1 = [e for e in exps if e.joint == "JN1" and e.xi_deg in (10.0, 70.0)][:12]
    t0 = time.perf_counter()
    est12 = GreyBoxIdentifier(parallel=ParallelOptions(workers=2)).fit(jn1)
    t_12 = time.perf_counter() - t0
    rel12 = {k: abs(v - truth_coefs[k]) / abs(truth_coefs[k]) for k, v in est12.coef_.items()
             if k in truth_coefs}
    ids12 = {e.trial_id for e in jn1}
    ratios12 = _rmse_over_floor(videos, [e for e in exps if e.trial_id not in ids12],
                                est12.coefficients_)
    out = {
        "coef_rel_error": rel,
        "identifiable": identifiable,
        "coef_rel_error_max_identifiable": max((rel[k] for k in identifiable), default=None),
        "coef_rel_error_12_trials": rel12,
        "identifiable_12_trials": est12.report_["identifiable"],
        "validation_rmse_over_noise_floor": float(np.mean(ratios)) if ratios else None,
        "validation_rmse_over_noise_floor_max": float(np.max(ratios)) if ratios else None,
        # the same with the 12-trial coefficients, on the 36 trials not fitted
        "validation_rmse_over_noise_floor_12_trials":
            float(np.mean(ratios12)) if ratios12 else None,
        "fit_seconds_one_trial": t_one,
        "fit_seconds_12_trials": t_12,
        "bootstrap_one_trial": boot.to_dict() | {"covers_truth": covers,
                                                 "seconds": t_boot},
        "n_trials_12": len(jn1),
        "converged": est.success_,
        "errors": [str(e) for e in errors],  # TrialFailure -> "<id>: failed: <stage>: <why>"
    }
    out["goals"] = GOALS
    out["pass"] = {k: (out[k] is not None and out[k] <= g) for k, g in GOALS.items()}
    if not identifiable:
        # "every coefficient the fit calls identifiable" is then vacuous: say so rather
        # than count it as met
        out["pass"]["coef_rel_error_max_identifiable"] = None
        out["note"] = ("the single-trial fit calls no coefficient identifiable (none pinned "
                       "to +-10 % at ~95 %); see the 12-trial keys")
    out["provenance"] = provenance(videos=str(videos), results=str(results))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.identification",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="videos")
    ap.add_argument("--results", default="results")
    ap.add_argument("--out", default="results/bench/identification.json")
    ap.add_argument("--bootstrap", type=int, default=20,
                    help="bootstrap replicates of the single-trial fit")
    args = ap.parse_args(argv)
    res = run(Path(args.videos), Path(args.results), n_bootstrap=args.bootstrap)
    atomic_write_json(args.out, res)
    print({k: res[k] for k in GOALS})
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
