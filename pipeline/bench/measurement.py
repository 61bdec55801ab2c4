"""The measurement's own error against truth: gait-locked lines, joint angles, calibration.

Figures of the whole-body measurement (keys of ``results/bench/vision.json``), from a
results folder tracked and estimated on a virtual-tank folder with truth:

* ``gait_locked_error_mm_s``: amplitude of the states' velocity error (states minus
  truth after the first 3 s) at the tail-beat harmonics k f, k = 1..4, for Vx and Vy,
  median and max over trials -- the lines every later stage would read as physics;
* ``joint_angle_rmse_deg``: the tracks' phi1..phi3 against truth (ok frames);
* ``xi_measured_abs_error_deg``: the estimation's measured xi against the truth's own
  (the truth joint angles passed through the same regression);
* ``velocity_calibration``: error / std RMS and the +-2 sigma coverage of Vx and Vy.
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection
from pathlib import Path

import numpy as np

from pipeline.estimation.joints import joint_motion
from pipeline.io import read_csv

#: the start-up left out of the steady figures, s
SKIP_S = 3.0
HARMONICS = (1, 2, 3, 4)


def harmonic_amplitudes(t: np.ndarray, e: np.ndarray, f: float,
                        harmonics: tuple[int, ...] = HARMONICS) -> dict[int, float]:  # fmt: skip
    """Amplitude of ``e`` at each harmonic k f (least squares with a mean and a trend)."""
    m = np.isfinite(e)
    t, e = t[m], e[m]
    if t.size < 20 or not math.isfinite(f) or f <= 0:
        return {k: math.nan for k in harmonics}
    cols = [np.ones_like(t), t - t.mean()]
    for k in harmonics:
        w = 2 * math.pi * k * f
        cols += [np.cos(w * t), np.sin(w * t)]
    c = np.linalg.lstsq(np.column_stack(cols), e, rcond=None)[0]
    return {k: float(math.hypot(c[2 + 2 * i], c[3 + 2 * i])) for i, k in enumerate(harmonics)}


def _trial(truth_path: Path, results: Path) -> dict | None:
    tid = truth_path.stem
    tp, sp = results / "tracks" / f"{tid}.csv", results / "states" / f"{tid}.csv"
    if not (tp.is_file() and sp.is_file()):
        return None
    truth, tracks, states = read_csv(truth_path), read_csv(tp), read_csv(sp)
    n = min(len(truth), len(tracks), len(states))
    tr, tk, st = truth.iloc[:n], tracks.iloc[:n], states.iloc[:n]
    t = tr.t.to_numpy(float)
    steady = t >= t[0] + SKIP_S
    f = float(np.nanmean(tr.f_tail.to_numpy(float)[steady]))
    out: dict = {"f_hz": f}
    for s in ("vx", "vy"):
        err = (st[s] - tr[s]).to_numpy(float)
        amp = harmonic_amplitudes(t[steady], err[steady], f)
        out[s] = {str(k): 1e3 * v for k, v in amp.items()}
        std = st[f"{s}_std"].to_numpy(float)
        z = err[steady] / std[steady]
        z = z[np.isfinite(z)]
        out[f"{s}_z_rms"] = float(np.sqrt(np.mean(z**2))) if z.size else math.nan
        out[f"{s}_coverage_2sigma"] = float(np.mean(np.abs(z) <= 2)) if z.size else math.nan
    ok = tk.quality.eq("ok").to_numpy()
    if all(c in tk for c in ("phi1", "phi2", "phi3")):
        e = np.degrees(tk[["phi1", "phi2", "phi3"]].to_numpy(float)
                       - tr[["phi1", "phi2", "phi3"]].to_numpy(float))[ok]  # fmt: skip
        out["phi_rmse_deg"] = [float(v) for v in np.sqrt(np.nanmean(e**2, axis=0))]
        out["phi_median_abs_deg"] = [float(v) for v in np.nanmedian(np.abs(e), axis=0)]
        summ = results / "states" / f"{tid}.json"
        meas = json.loads(summ.read_text()).get("joints") if summ.is_file() else None
        psi = 2 * math.pi * np.cumsum(tr.f_tail.to_numpy(float)) * np.r_[0, np.diff(t)].mean()
        ref = joint_motion(t, tr[["phi1", "phi2", "phi3"]].to_numpy(float),
                           np.ones(n, bool), psi)  # fmt: skip
        if meas and ref:
            d = meas["xi_deg"] - ref["xi_deg"]
            out["xi_abs_error_deg"] = abs(math.degrees(math.atan2(math.sin(math.radians(d)),
                                                                  math.cos(math.radians(d)))))
            out["xi_truth_deg"] = ref["xi_deg"]
            out["xi_measured_deg"] = meas["xi_deg"]
            out["xi_std_deg"] = meas["xi_std_deg"]
    return out


def measurement_figures(videos: Path, results: Path,
                        trials: Collection[str] | None = None) -> dict:  # fmt: skip
    """The module's figures over every trial of ``videos/truth`` with results (only
    those named in ``trials`` when given)."""
    per = {}
    for truth_path in sorted((Path(videos) / "truth").glob("*.csv")):
        if trials is not None and truth_path.stem not in trials:
            continue
        r = _trial(truth_path, Path(results))
        if r is not None:
            per[truth_path.stem] = r
    return summarise(per)


def summarise(per: dict[str, dict]) -> dict:
    """The figures over trials from their per-trial records (``per_trial`` of
    :func:`measurement_figures`; records of several folders pool by merging, with
    distinct keys)."""
    if not per:
        return {"n_trials": 0}

    def stat(vals: list[float]) -> dict:
        a = np.asarray([v for v in vals if math.isfinite(v)], float)
        return {"median": float(np.median(a)), "max": float(np.max(a))} if a.size else {}

    lines = {s: {f"{k}f": stat([p[s][str(k)] for p in per.values()]) for k in HARMONICS}
             for s in ("vx", "vy")}  # fmt: skip
    out: dict = {"n_trials": len(per), "gait_locked_error_mm_s": lines,
                 "gait_locked_goal_mm_s": {"median": 0.5, "max": 1.5}}  # fmt: skip
    out["velocity_calibration"] = {
        s: {"error_over_std_rms": stat([p[f"{s}_z_rms"] for p in per.values()]),
            "coverage_2sigma": stat([p[f"{s}_coverage_2sigma"] for p in per.values()])}
        for s in ("vx", "vy")}  # fmt: skip
    with_phi = [p for p in per.values() if "phi_rmse_deg" in p]
    if with_phi:
        rm = np.array([p["phi_rmse_deg"] for p in with_phi])
        md = np.array([p["phi_median_abs_deg"] for p in with_phi])
        out["joint_angle_rmse_deg"] = {f"phi{k + 1}": stat(list(rm[:, k])) for k in range(3)}
        out["joint_angle_median_abs_deg"] = {f"phi{k + 1}": stat(list(md[:, k]))
                                             for k in range(3)}  # fmt: skip
        xi = [p["xi_abs_error_deg"] for p in with_phi if "xi_abs_error_deg" in p]
        out["xi_measured_abs_error_deg"] = stat(xi)
    out["per_trial"] = per
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    from pipeline.io import atomic_write_json

    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.measurement",
                                 description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--videos", required=True, help="virtual-tank folder with truth/")
    ap.add_argument("--results", required=True, help="results folder (tracks/, states/)")
    ap.add_argument("--out", required=True, help="JSON file to write")
    args = ap.parse_args(argv)
    atomic_write_json(args.out, measurement_figures(Path(args.videos), Path(args.results)))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
