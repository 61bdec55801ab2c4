"""The gap diagnosis on a model-form mismatch folder: is the mismatch detected, and does
the plain-language "where" name the right signal and feature?

A mismatch folder's truth is simulated with other :class:`ModelConventions` than the
analysis assumes (:mod:`pipeline.bench.mismatch`).  The diagnosis runs blind on its
states with the identification's coefficients, as ``make gap`` does.  It is scored on:

* **detected**: its verdict is not ``none``, counted only where the published model's
  RMSE exceeds twice the noise floor (a smaller mismatch may rightly pass unseen);
* **where named right**: the diagnosis's leading published-model feature (the one the
  report's first sentence states) has the signal and kind (start-up, harmonic amplitude
  or phase, mean offset, ...) of the *true* model-form difference.  That reference is the
  same decomposition (:func:`pipeline.gap.where.decompose`, :func:`leading_features`) of
  the noise-free truth minus the analysis' model with the TRUE coefficients: where the
  model form differs, with no measurement and no fit in between.  A second reference uses
  the fitted coefficients instead (``expected_fitted``): what is left to see once the
  identification has absorbed what it can.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import read_csv

#: the diagnosis's budget on a mismatch folder (as the gap bench's folders)
GAP_FIT = {"max_nfev": 5, "max_nfev_null": 10}
GAP_TRIALS = 8
N_BOOT = 200


def noise_free(exps: Sequence[Any], truth_dir: Path) -> list[Any]:
    """The experiments with their outputs, start pose and f replaced by the truth's."""
    out = []
    for e in exps:
        tr = read_csv(truth_dir / f"{e.trial_id}.csv")
        n = e.t.size
        outputs = {k: tr[k].to_numpy(float)[:n] for k in e.outputs if k in tr}
        out.append(dataclasses.replace(
            e, outputs={**e.outputs, **outputs},
            tail_beat_frequency=float(np.nanmean(tr.f_tail.to_numpy(float))),
            initial_pose=(float(tr.x0.iloc[0]), float(tr.y0.iloc[0]),
                          float(tr.theta0.iloc[0]))))
    return out


def expected_features(exps: Sequence[Any], coefficients: dict[str, float],
                      floor: dict[str, Any], *, top: int = 3) -> list[dict[str, Any]]:
    """The leading features of ``exps``' residual against the model with
    ``coefficients``: the same decomposition the diagnosis's WHERE runs (no lines)."""
    from pipeline.gap.diagnose import _published
    from pipeline.gap.options import GapOptions
    from pipeline.gap.where import SIGNALS, decompose, leading_features, residual_power
    from pipeline.model.params import FishParams

    opts = GapOptions()
    res, sim, _ = _published(list(exps), coefficients, FishParams(), opts)
    dec: dict[str, Any] = {}
    power: dict[str, Any] = {}
    for e in exps:
        tid = e.trial_id
        dec[tid], power[tid] = {}, {}
        for s in SIGNALS:
            sig = floor["per_trial"][tid][s]
            d = decompose(e, res[tid][s], sim[tid][s], sig, 0.5, opts.where, None)
            dec[tid][s] = {k: {kk: vv for kk, vv in v.items() if kk != "bins"}
                           for k, v in d.items()}
            power[tid][s] = residual_power(res[tid][s], sig)
    details = {"z_significant": opts.where.z_significant,
               "decomposition": {"published": dec}, "power": {"published": power}}
    return leading_features(details, "published", top=top)


def _label(feature: dict[str, Any] | None) -> tuple[str, str] | None:
    return None if feature is None else (feature["signal"], feature["kind"])


def diagnose_case(states: Path, videos: Path, coefficients: dict[str, float],
                  identifiable: Sequence[str], *, error_model=None,
                  measurement_lines: dict[str, Any] | None = None) -> dict[str, Any]:
    """Diagnose one mismatch folder blind, then score detection and "where".

    The measurement floor's lines are ``measurement_lines`` (a video folder's own
    calibration pass, ``measurement_floor.json``'s record) when given, else the drawn
    lines' allowance of ``error_model`` (a state-space folder), else none.
    """
    from pipeline.gap.diagnose import diagnose
    from pipeline.gap.metrics import noise_floor
    from pipeline.gap.options import GapOptions
    from pipeline.identification import load_experiments
    from pipeline.model.params import FishParams

    t0 = time.perf_counter()
    exps, _ = load_experiments(states, videos)
    opts = GapOptions.from_dict({"fit": GAP_FIT, "verdict": {"n_boot": N_BOOT},
                                 "trials": {"max_trials": GAP_TRIALS},
                                 "where": {"per_trial_fits": False}}, source="mismatch bench")
    lines = measurement_lines
    if lines is None and error_model is not None:
        lines = error_model.line_allowance()
    d = diagnose(exps, coefficients, base_identifiable=list(identifiable), options=opts,
                 workers=1, measurement_lines=lines)
    d.pop("_objects", None)
    leads = ((d.get("where_details") or {}).get("leading") or {}).get("published") or []
    # ---- scoring: the truth read only now
    clean = noise_free(exps, videos / "truth")
    floor = noise_floor(exps, opts.trials)
    truth = FishParams().hydro.values("identified")
    exp_true = expected_features(clean, truth, floor)
    exp_fit = expected_features(clean, coefficients, floor)
    pub, nf = d["baseline"]["rmse"]["combined"], d["noise_floor"]["pooled"]["combined"]
    got = _label(leads[0] if leads else None)
    return {
        "verdict": d["verdict"]["effect"], "confidence": d["verdict"]["confidence"],
        "published_rmse": pub, "noise_floor": nf,
        "eligible": bool(pub > 2 * nf), "detected": d["verdict"]["effect"] != "none",
        "where_leading": [_label(f) for f in leads[:3]],
        "expected_true": [_label(f) for f in exp_true],
        "expected_fitted": [_label(f) for f in exp_fit],
        "where_right": got is not None and bool(exp_true) and got == _label(exp_true[0]),
        "where_right_fitted": (got is not None and bool(exp_fit)
                               and got == _label(exp_fit[0])),
        "where_in_true_top3": got is not None and got in [_label(f) for f in exp_true],
        "seconds": time.perf_counter() - t0,
    }


def score(cases: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Detection and "where" figures over the cases' ``gap`` records."""
    # the control (the analysis' own conventions) is a false-alarm check, not a mismatch
    mism = [c["gap"] for c in cases if c.get("gap") and c.get("case") != "none"]
    elig = [r for r in mism if r["eligible"]]

    def frac(xs):
        return float(np.mean(xs)) if xs else None

    # the literal rule's floor is the estimation std; the control's own published RMSE
    # (the same measurement, no mismatch: the start-up, f drift and lines the std leaves
    # out) is the floor a mismatch has to clear by 2x to be plainly there
    ctrl = next((c["gap"] for c in cases if c.get("case") == "none" and c.get("gap")), None)
    control = ctrl["published_rmse"] if ctrl else None
    elig_c = [r for r in mism if control is not None and r["published_rmse"] > 2 * control]
    return {"detected": frac([r["detected"] for r in elig]), "n_eligible": len(elig),
            "detected_vs_control": frac([r["detected"] for r in elig_c]),
            "n_eligible_vs_control": len(elig_c),
            "where_right_vs_control": frac([r["where_right"] for r in elig_c]),
            "control_published_rmse": control,
            "where_right": frac([r["where_right"] for r in elig]),
            "where_right_fitted": frac([r["where_right_fitted"] for r in elig]),
            "where_in_true_top3": frac([r["where_in_true_top3"] for r in elig]),
            "control_verdict": ctrl["verdict"] if ctrl else None,
            "goals": {"detected": ">= 0.9", "where_right": ">= 0.8"}}
