"""Vision + estimation accuracy benchmark -> ``results/bench/vision.json``.

Scores the tracks and states the pipeline made from the default 48-trial virtual-tank
folder (``make all``) against ``truth/`` (only benchmarks read truth):
``position_rmse_m`` (head-link CM; goal <= 0.002), ``heading_rmse_deg`` (<= 1.0),
``vx_rmse``/``vy_rmse`` (smoothed states; <= 0.005 m/s), ``f_tail_abs_error_hz``
(<= 0.01), ``lost_frames_fraction`` (clean videos: 0).  The same metrics for a harder
variant (more noise and blur, 640x512, 25 fps) under ``hard``, and for the same 48 trials
in another virtual tank (``unseen_tank``: folder seed 1, other scenes, lights and
glare than the default set the tracker was developed on), without goals.
Throughput: ``tracking_fps_over_decode_fps`` (>= 0.8) and
``estimation_seconds_per_trial`` (<= 0.2, wall clock; ``estimation_cpu_seconds_per_trial``
is this process's CPU time for the same calls, and ``load_average_1min`` the machine's
load: both figures depend on what else runs).  ``error_model`` is the measured error of
the states (bias, std, correlation time) that the gap benchmark draws noise from.
``peak_rss_mb``: the tracking's peak resident memory per trial (the trial's own
high-water mark, recorded in each trial's tracks summary), its maximum and median.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.bench.measurement import measurement_figures
from pipeline.identification.experiment import measured_end
from pipeline.io import atomic_write_json, provenance, read_csv

GOALS = {"position_rmse_m": 0.002, "heading_rmse_deg": 1.0, "vx_rmse": 0.005,
         "vy_rmse": 0.005, "f_tail_abs_error_hz": 0.01, "lost_frames_fraction": 0.0,
         "tracking_fps_over_decode_fps": 0.8, "estimation_seconds_per_trial": 0.2}
MIN_IS_GOOD = {"tracking_fps_over_decode_fps"}


def _corr_time(err: np.ndarray, dt: float) -> float:
    e = err[np.isfinite(err)]
    e = e - e.mean()
    if e.size < 10 or not np.any(e):
        return 0.0
    rho = float(e[:-1] @ e[1:] / (e @ e))
    return float(-dt / math.log(rho)) if 0 < rho < 1 else 0.0


def score(videos: Path, results: Path) -> dict:
    """Accuracy of ``results/tracks`` and ``results/states`` against ``videos/truth``."""
    pos, head, vx, vy, fer, lost, n_frames = [], [], [], [], [], 0, 0
    span_v: list[np.ndarray] = []
    after = 0
    flags: dict[str, int] = {}
    errs = {"vx": [], "vy": [], "x0": []}
    taus = {"vx": [], "x0": []}
    per_trial = {}
    for truth_path in sorted((videos / "truth").glob("*.csv")):
        tid = truth_path.stem
        tp, sp = results / "tracks" / f"{tid}.csv", results / "states" / f"{tid}.csv"
        if not (tp.is_file() and sp.is_file()):
            continue
        truth, tracks, states = read_csv(truth_path), read_csv(tp), read_csv(sp)
        n = min(len(truth), len(tracks))
        tr, tk = truth.iloc[:n], tracks.iloc[:n]
        ok = tk.quality.eq("ok").to_numpy() & tk.x0.notna().to_numpy()
        # lost = every frame without a trusted pose: flagged lost (no fish found) or
        # reflection (found, pose not trusted); both are predict-only in the filter
        lost += int((~tk.quality.isin(["ok", "wall"])).sum())
        for q, c in tk.quality.value_counts().items():
            flags[str(q)] = flags.get(str(q), 0) + int(c)
        n_frames += n
        d = np.hypot(tk.x0 - tr.x0, tk.y0 - tr.y0).to_numpy()[ok]
        dth = np.degrees(np.angle(np.exp(1j * (tk.theta0 - tr.theta0).to_numpy()[ok])))
        pos.append(d)
        head.append(dth)
        m = min(len(states), len(truth))
        st, tr2 = states.iloc[:m], truth.iloc[:m]
        ex = (st.vx - tr2.vx).to_numpy()
        ey = (st.vy - tr2.vy).to_numpy()
        vx.append(ex)
        vy.append(ey)
        # the span the filter measured: up to its last measured frame (after it, the
        # states are an extrapolation, which the identification leaves out)
        end = measured_end(st.lost.to_numpy()) if "lost" in st else m
        span_v.append(np.c_[ex[:end], ey[:end]])
        after += m - end
        errs["vx"].append(ex)
        errs["vy"].append(ey)
        errs["x0"].append((st.x0 - tr2.x0).to_numpy())
        dt = float(np.median(np.diff(tr2.t)))
        taus["vx"].append(_corr_time(ex, dt))
        taus["x0"].append(_corr_time((st.x0 - tr2.x0).to_numpy(), dt))
        fe = float(np.nanmean(np.abs(st.f_tail - tr2.f_tail)))
        fer.append(fe)
        per_trial[tid] = {"position_rmse_m": float(np.sqrt(np.mean(d**2))),
                          "heading_rmse_deg": float(np.sqrt(np.mean(dth**2))),
                          "vx_rmse": float(np.sqrt(np.nanmean(ex**2))),
                          "vy_rmse": float(np.sqrt(np.nanmean(ey**2))),
                          "f_tail_abs_error_hz": fe}
    if not per_trial:
        raise SystemExit(f"{results}: no tracks/states matching {videos}/truth; run make all")

    def rms(chunks):
        a = np.concatenate(chunks)
        return float(np.sqrt(np.nanmean(a**2)))

    allv = np.concatenate(errs["vx"] + errs["vy"])
    span = np.concatenate(span_v)
    return {
        "position_rmse_m": rms(pos), "heading_rmse_deg": rms(head), "vx_rmse": rms(vx),
        "vy_rmse": rms(vy), "f_tail_abs_error_hz": float(np.mean(fer)),
        "lost_frames_fraction": lost / max(n_frames, 1), "n_trials": len(per_trial),
        "frames": n_frames, "quality_counts": flags,
        "measured_span": {
            "vx_rmse": float(np.sqrt(np.nanmean(span[:, 0] ** 2))),
            "vy_rmse": float(np.sqrt(np.nanmean(span[:, 1] ** 2))),
            "frames_after_last_measurement": int(after),
        },
        "per_trial": per_trial,
        "error_model": {
            "velocity_std": float(np.nanstd(allv)),
            "velocity_bias": [float(np.nanmean(np.concatenate(errs["vx"]))),
                              float(np.nanmean(np.concatenate(errs["vy"])))],
            "velocity_tau_s": float(np.median(taus["vx"])),
            "position_std": float(np.nanstd(np.concatenate(errs["x0"]))),
            "position_tau_s": float(np.median(taus["x0"])),
            "frequency_std": float(np.std(fer)) if len(fer) > 1 else 0.0,
        },
    }


def memory(results: Path) -> dict:
    """Peak resident memory of the tracking per trial, from the tracks summaries.

    Each summary records the trial's own high-water mark (``peak_rss_mb``, see
    :func:`pipeline.vision.stream.peak_rss_mb`), also when one process tracks several.
    """
    per = {}
    for p in sorted((results / "tracks").glob("*.json")):
        try:
            v = json.loads(p.read_text()).get("peak_rss_mb")
        except (OSError, ValueError):
            continue
        if isinstance(v, (int, float)):
            per[p.stem] = float(v)
    if not per:
        return {}
    vals = np.array(list(per.values()))
    return {"peak_rss_mb": {"max": float(vals.max()), "median": float(np.median(vals)),
                            "per_trial": per}}


def _run_stage(args: list[str]) -> None:
    """``python <args>`` in a fresh interpreter (a failing trial only loses that trial)."""
    subprocess.run([sys.executable, *args], check=False)


#: Makes the hard variant's folder: run in a fresh interpreter, because forking the
#: renderer's worker pool from this process (which has run the tracker's reader threads
#: and numba's) deadlocks the workers on locks held by those threads.
_MAKE_HARD = """
import sys
from pipeline.synth.generate import HARD, make_folder
from pipeline.synth.trials import default_trials
n, workers = int(sys.argv[2]), int(sys.argv[3])
specs = default_trials()[:: max(1, 48 // n)][:n]
make_folder(specs, sys.argv[1], settings=HARD, workers=workers, progress=False)
"""


#: Makes the unseen tank's folder (fresh interpreter, as for the hard variant).
_MAKE_UNSEEN = """
import sys
from pipeline.synth.generate import make_folder
from pipeline.synth.trials import default_trials
seed, workers = int(sys.argv[2]), int(sys.argv[3])
make_folder(default_trials(seed=seed), sys.argv[1], workers=workers, progress=False)
"""


def _track_and_score(v: Path, r: Path) -> dict:
    """Track and estimate the folder ``v`` into ``r`` (fresh interpreters) and score it."""
    _run_stage(["-m", "pipeline.vision", "--videos", str(v), "--out", str(r / "tracks")])
    _run_stage(["-m", "pipeline.estimation", "--tracks", str(r / "tracks"), "--videos",
                str(v), "--out", str(r / "states")])
    out = score(v, r)
    out["measurement"] = {k: val for k, val in measurement_figures(v, r).items()
                          if k != "per_trial"}  # fmt: skip
    out.update(memory(r))
    return out


def unseen_tank(seed: int = 1, workers: int = 2) -> dict:
    """Make, track and score the default 48 trials in another virtual tank (``seed``).

    Why: the tracker's options were developed and measured on the default folder (seed
    0); a lab's tank is none of them.  The same trials recorded in other scenes (floor,
    lights, glare patches, caustics) show how far the default set's figures carry over.
    """
    with tempfile.TemporaryDirectory() as tmp:
        v, r = Path(tmp) / "videos", Path(tmp) / "results"
        _run_stage(["-c", _MAKE_UNSEEN, str(v), str(seed), str(workers)])
        out = _track_and_score(v, r)
        out["settings"] = {"seed": seed, "trials": sorted(out["per_trial"])}
        return out


def hard_variant(workers: int = 2, n_trials: int = 8) -> dict:
    """Make, track and score the harder variant on a subset of the default set."""
    with tempfile.TemporaryDirectory() as tmp:
        v, r = Path(tmp) / "videos", Path(tmp) / "results"
        _run_stage(["-c", _MAKE_HARD, str(v), str(n_trials), str(workers)])
        out = _track_and_score(v, r)
        from pipeline.synth.generate import HARD

        out["settings"] = {"width": HARD.width, "height": HARD.height, "fps": HARD.fps,
                           "noise": HARD.noise, "exposure_s": HARD.exposure,
                           "trials": sorted(out["per_trial"])}  # fmt: skip
        return out


def throughput(videos: Path, n_videos: int = 3, repeats: int = 5) -> dict:
    """Tracking fps over bare-decode fps: the median over ``n_videos`` spread over the set
    (the first is a clean trial; trials with glare also pay for the template fits), each
    the ratio of medians over ``repeats`` rounds (one round's ratio varies by +-0.1 on
    this 2-core VM, and now and then a round stalls to 0.3: measured)."""
    from pipeline.vision.bench import measure_throughput

    vids = sorted(videos.glob("*.mp4"))
    if not vids:
        return {}
    pick = sorted({vids[int(i)] for i in np.linspace(0, len(vids) - 1, n_videos).round()})
    runs = [measure_throughput(v, v.with_suffix(".json"), repeats=repeats) for v in pick]
    ratios = [m["ratio"] for m in runs]
    return {"tracking_fps_over_decode_fps": float(np.median(ratios)),
            "throughput": {"median_ratio": float(np.median(ratios)), "min_ratio": min(ratios),
                           "runs": runs}}  # fmt: skip


def estimation_speed(results: Path) -> dict:
    """Median wall-clock (the goal's figure) and CPU seconds of one trial's estimation.

    The CPU time of this process shows the code's own cost when other processes share
    the cores (the wall-clock figure then grows with the machine's load).
    """
    from pipeline.estimation import estimate_trial

    tracks = sorted((results / "tracks").glob("*.csv"))[:5]
    wall, cpu = [], []
    for p in tracks:
        df = read_csv(p)
        estimate_trial(df)  # warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        estimate_trial(df)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    def med(v: list[float]) -> float:
        return float(np.median(v)) if v else float("nan")

    return {"estimation_seconds_per_trial": med(wall),
            "estimation_cpu_seconds_per_trial": med(cpu)}


def seed_list(text: str) -> list[int]:
    """``"1,2,3"`` -> [1, 2, 3]: distinct non-negative folder seeds, at least one."""
    try:
        seeds = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give seeds as integers, e.g. 1,2,3") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: give distinct seeds >= 0, e.g. 1,2,3")
    return seeds


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.vision",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="videos")
    ap.add_argument("--results", default="results")
    ap.add_argument("--out", default="results/bench/vision.json")
    ap.add_argument("--no-hard", action="store_true")
    ap.add_argument("--no-unseen", action="store_true",
                    help="skip the unseen tank (48 trials in another scene, ~5 min)")
    ap.add_argument("--unseen-seeds", type=seed_list, default=[1], metavar="S[,S...]",
                    help="folder seeds of the unseen tanks (default 1; ~5 min each): the "
                         "first is reported as unseen_tank, all under unseen_tanks")
    args = ap.parse_args(argv)
    videos, results = Path(args.videos), Path(args.results)
    out = score(videos, results)
    # the whole-body measurement's figures (gait-locked lines, joint angles, calibration)
    out["measurement"] = {k: v for k, v in measurement_figures(videos, results).items()
                          if k != "per_trial"}  # fmt: skip
    out.update(memory(results))
    out.update(throughput(videos))
    out.update(estimation_speed(results))
    try:
        out["load_average_1min"] = os.getloadavg()[0]  # context of the timing figures
    except OSError:
        pass
    if not args.no_hard:
        out["hard"] = hard_variant()
    if not args.no_unseen:
        tanks = {str(seed): unseen_tank(seed) for seed in args.unseen_seeds}
        out["unseen_tank"] = tanks[str(args.unseen_seeds[0])]
        if len(tanks) > 1:
            out["unseen_tanks"] = tanks
    out["goals"] = GOALS
    out["pass"] = {k: (out[k] >= g if k in MIN_IS_GOOD else out[k] <= g)
                   for k, g in GOALS.items() if k in out}
    out["provenance"] = provenance(videos=str(videos), results=str(results))
    atomic_write_json(args.out, out)
    print({k: out.get(k) for k in GOALS})
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
