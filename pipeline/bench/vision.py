"""Vision + estimation accuracy benchmark -> ``results/bench/vision.json``.

Scores the tracks and states the pipeline made from the default 48-trial virtual-tank
folder (``make all``) against ``truth/`` (only benchmarks read truth):
``position_rmse_m`` (head-link CM; goal <= 0.002), ``heading_rmse_deg`` (<= 1.0),
``vx_rmse``/``vy_rmse`` (smoothed states; <= 0.005 m/s), ``f_tail_abs_error_hz``
(<= 0.01), ``lost_frames_fraction`` (clean videos: 0).  The same metrics for a harder
variant (more noise and blur, 640x512, 25 fps) under ``hard``; for default trials in
other virtual tanks (folder seeds 1-5, other scenes, lights and glare than the default
set the tracker was developed on; 8 trials each by default): ``unseen_tank`` (the first
seed), ``unseen_tanks`` and ``unseen_tanks_summary`` (per seed and pooled); and for 12
default trials drawn with another outline of the robot and tracked with the nominal
description (``outline_mismatch``, beside the default's figures of the same trials and
their ratios, goal <= 1.5: docs/decisions/vision-outline-mismatch.md).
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
from collections.abc import Collection, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pipeline.bench.measurement import measurement_figures, summarise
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


def score(videos: Path, results: Path, trials: Collection[str] | None = None) -> dict:
    """Accuracy of ``results/tracks`` and ``results/states`` against ``videos/truth``
    (only the trials named in ``trials`` when given)."""
    pos, head, vx, vy, fer, lost, n_frames = [], [], [], [], [], 0, 0
    n_flagged = 0
    span_v: list[np.ndarray] = []
    after = 0
    flags: dict[str, int] = {}
    errs = {"vx": [], "vy": [], "x0": []}
    taus = {"vx": [], "x0": []}
    per_trial = {}
    for truth_path in sorted((videos / "truth").glob("*.csv")):
        tid = truth_path.stem
        if trials is not None and tid not in trials:
            continue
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
        flagged = int((~tk.quality.eq("ok")).sum())  # every frame not ok, wall included
        n_flagged += flagged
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
                          "f_tail_abs_error_hz": fe, "frames": int(n),
                          "lost_frames": int((~tk.quality.isin(["ok", "wall"])).sum()),
                          "flagged_frames": flagged}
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
        "flagged_frames_fraction": n_flagged / max(n_frames, 1),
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


#: Makes a folder of default trials (fresh interpreter, as for the hard variant): argv
#: folder, folder seed, outline (RenderSettings.outline), workers, comma list of trial
#: ids ("" = all 48).
_MAKE_TRIALS = """
import sys
from pipeline.synth.generate import RenderSettings, make_folder
from pipeline.synth.trials import default_trials
out, seed, outline, workers, ids = sys.argv[1:6]
seed, workers = int(seed), int(workers)
keep = set(ids.split(",")) if ids else None
specs = [s for s in default_trials(seed=seed) if keep is None or s.trial_id in keep]
make_folder(specs, out, settings=RenderSettings(outline=outline), workers=workers,
            progress=False)
"""

#: the outline-mismatch goal: position and gait-locked errors within this factor of the
#: default folder's on the same trials (issue 21)
OUTLINE_RATIO_GOAL = 1.5


def spread_trials(n: int, offset: int = 0) -> list[str]:
    """``n`` trial ids of the default set spread over the builds, omegas, xis and looks.

    Trial ``k`` is build ``k % 4`` at position ``(offset + k % 4 + (k // 4) step) % 12``
    of that build's 12 trials (xi 10 then 70, omega ascending), ``step = 12 //
    ceil(n / 4)``: 12 trials cover each build at both xi, every omega twice and both
    looks equally; 8 cover each build at both xi and 4 omegas (an ``offset`` shifts
    them, so several tanks together cover them all).  ``n >= 48``: the whole set.
    """
    from pipeline.synth.trials import DEFAULT_JOINTS, default_trials

    specs = default_trials()
    if n >= len(specs):
        return [s.trial_id for s in specs]
    nj = len(DEFAULT_JOINTS)
    per = len(specs) // nj
    step = max(1, per // -(-int(n) // nj))
    picks = [specs[(k % nj) * per + (offset + k % nj + (k // nj) * step) % per].trial_id
             for k in range(int(n))]  # fmt: skip
    return sorted(dict.fromkeys(picks))


def _track_and_score(v: Path, r: Path, per_trial: dict | None = None) -> dict:
    """Track and estimate the folder ``v`` into ``r`` (fresh interpreters) and score it
    (the measurement's per-trial records go into ``per_trial`` when given)."""
    _run_stage(["-m", "pipeline.vision", "--videos", str(v), "--out", str(r / "tracks")])
    _run_stage(["-m", "pipeline.estimation", "--tracks", str(r / "tracks"), "--videos",
                str(v), "--out", str(r / "states")])
    out = score(v, r)
    figs = measurement_figures(v, r)
    if per_trial is not None:
        per_trial.update(figs.get("per_trial", {}))
    out["measurement"] = {k: val for k, val in figs.items() if k != "per_trial"}
    out.update(memory(r))
    return out


@contextmanager
def _workdir(work: Path | None) -> Iterator[Path]:
    """``work`` (kept: its videos and results can be looked at) or a temporary folder."""
    if work is not None:
        Path(work).mkdir(parents=True, exist_ok=True)
        yield Path(work)
        return
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(tmp)


def headline(figs: dict) -> dict:
    """The figures a section is compared by: tracking, states, gait-locked lines
    (median and max per signal and harmonic), joint angles, xi, lost and flagged."""
    m = figs.get("measurement", {})
    out = {k: figs.get(k) for k in ("position_rmse_m", "heading_rmse_deg", "vx_rmse",
                                    "vy_rmse", "f_tail_abs_error_hz", "lost_frames_fraction",
                                    "flagged_frames_fraction", "n_trials")}  # fmt: skip
    out["gait_locked_error_mm_s"] = m.get("gait_locked_error_mm_s")
    out["joint_angle_rmse_deg"] = m.get("joint_angle_rmse_deg")
    out["xi_measured_abs_error_deg"] = m.get("xi_measured_abs_error_deg")
    return out


def _leaves(d: dict, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a nested dict by dotted key."""
    out: dict[str, float] = {}
    for k, v in (d or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_leaves(v, key + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and k != "n_trials":
            out[key] = float(v)
    return out


def ratio_to_default(section: dict, default: dict) -> dict:
    """Each headline figure of ``section`` over the default's (dotted keys; None where
    the default's is 0 or missing), and whether the position and each gait-locked line
    stay within :data:`OUTLINE_RATIO_GOAL` of the default's."""
    a, b = _leaves(headline(section)), _leaves(headline(default))
    ratios = {k: (a[k] / b[k] if b.get(k) else None) for k in a if k in b}
    judged = [k for k in ratios if k == "position_rmse_m" or k.startswith("gait_locked")]
    passed = {k: ratios[k] is not None and ratios[k] <= OUTLINE_RATIO_GOAL for k in judged}
    return {"ratios": ratios, "goal": OUTLINE_RATIO_GOAL, "pass": passed,
            "all_pass": bool(passed) and all(passed.values())}  # fmt: skip


def outline_mismatch(videos: Path, results: Path, *, n_trials: int = 12, workers: int = 2,
                     outline: str = "perturbed", work: Path | None = None) -> dict:
    """Render default trials with another outline, track them with the nominal
    description, score them beside the default folder's figures of the same trials.

    Why: the tracker is given the robot's description, and a real robot's outline is
    never exactly it (docs/decisions/vision-outline-mismatch.md).  The trials
    (:func:`spread_trials`) are the default set's (seed 0: the same truth as
    ``videos``), drawn with ``RenderSettings(outline=outline)``; ``results`` holds the
    default folder's tracks and states (``make all``).
    """
    ids = spread_trials(n_trials)
    with _workdir(work) as tmp:
        v, r = tmp / "videos", tmp / "results"
        _run_stage(["-c", _MAKE_TRIALS, str(v), "0", outline, str(workers), ",".join(ids)])
        out = _track_and_score(v, r)
    out["settings"] = {"outline": outline, "seed": 0, "trials": ids}
    try:
        default = score(videos, results, trials=ids)
    except SystemExit:  # the default folder's results lack these trials
        out["default_same_trials"] = None
        return out
    default["measurement"] = {k: val for k, val in
                              measurement_figures(videos, results, trials=ids).items()
                              if k != "per_trial"}  # fmt: skip
    out["default_same_trials"] = headline(default)
    out["ratio_to_default"] = ratio_to_default(out, default)
    return out


def unseen_tank(seed: int = 1, workers: int = 2, n_trials: int = 48, *,
                work: Path | None = None, per_trial: dict | None = None) -> dict:
    """Make, track and score default trials in another virtual tank (``seed``).

    Why: the tracker's options were developed and measured on the default folder (seed
    0); a lab's tank is none of them.  The same trials recorded in other scenes (floor,
    lights, glare patches, caustics) show how far the default set's figures carry over.
    ``n_trials < 48`` takes :func:`spread_trials` shifted by the seed (several tanks
    together cover the set); ``per_trial`` collects the measurement's per-trial records.
    """
    ids = spread_trials(n_trials, offset=seed - 1)
    with _workdir(work) as tmp:
        v, r = tmp / "videos", tmp / "results"
        sel = "" if len(ids) >= 48 else ",".join(ids)
        _run_stage(["-c", _MAKE_TRIALS, str(v), str(seed), "nominal", str(workers), sel])
        out = _track_and_score(v, r, per_trial)
    out["settings"] = {"seed": seed, "trials": sorted(out["per_trial"])}
    return out


def pool_tanks(tanks: dict[str, dict], per_trial: dict[str, dict[str, dict]]) -> dict:
    """The unseen tanks' headline figures per seed and pooled over every tank's trials.

    Tracking and state errors pool as frame-weighted RMS of the trials' figures, lost
    and flagged as frame counts; the measurement's figures from the trials' records
    (``per_trial``: seed -> trial -> record).
    """
    rows = [t["per_trial"][tid] for t in tanks.values() for tid in t.get("per_trial", {})]
    n = np.array([r["frames"] for r in rows], float)
    pooled: dict = {"n_trials": len(rows), "frames": int(n.sum())}
    for k in ("position_rmse_m", "heading_rmse_deg", "vx_rmse", "vy_rmse"):
        pooled[k] = float(np.sqrt(np.sum(n * np.array([r[k] for r in rows]) ** 2) / n.sum()))
    pooled["f_tail_abs_error_hz"] = float(np.mean([r["f_tail_abs_error_hz"] for r in rows]))
    for k in ("lost", "flagged"):
        pooled[f"{k}_frames_fraction"] = float(sum(r[f"{k}_frames"] for r in rows) / n.sum())
    merged = {f"{seed}/{tid}": rec for seed, recs in per_trial.items()
              for tid, rec in recs.items()}  # fmt: skip
    pooled["measurement"] = {k: v for k, v in summarise(merged).items() if k != "per_trial"}
    return {"per_seed": {seed: headline(t) for seed, t in tanks.items()},
            "pooled": headline(pooled)}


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


def unseen_tanks(seeds: Sequence[int], n_trials: int, *, workers: int = 2,
                 work: Path | None = None) -> dict:
    """The vision.json entries of the unseen tanks: ``unseen_tank`` (the first seed),
    ``unseen_tanks`` (every seed, when several) and ``unseen_tanks_summary`` (headline
    figures per seed and pooled)."""
    tanks, per = {}, {}
    for seed in seeds:
        per[str(seed)] = {}
        tanks[str(seed)] = unseen_tank(seed, workers, n_trials, per_trial=per[str(seed)],
                                       work=None if work is None else Path(work) / f"seed{seed}")
    out = {"unseen_tank": tanks[str(seeds[0])], "unseen_tanks_summary": pool_tanks(tanks, per)}
    if len(tanks) > 1:
        out["unseen_tanks"] = tanks
    return out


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
                    help="skip the unseen tanks (--unseen-trials trials in each of the "
                         "--unseen-seeds scenes)")
    ap.add_argument("--unseen-seeds", type=seed_list, default=[1, 2, 3, 4, 5],
                    metavar="S[,S...]",
                    help="folder seeds of the unseen tanks (default 1,2,3,4,5): the first "
                         "is reported as unseen_tank, all under unseen_tanks, their "
                         "figures per seed and pooled under unseen_tanks_summary")
    ap.add_argument("--unseen-trials", type=int, default=8, metavar="N",
                    help="default trials per unseen tank, spread over builds, omegas and "
                         "xi (default 8, ~1 min each; 48: the whole set, ~5 min)")
    ap.add_argument("--no-outline", action="store_true",
                    help="skip the outline-mismatch folder")
    ap.add_argument("--outline-trials", type=int, default=12, metavar="N",
                    help="default trials drawn with the perturbed outline and tracked with "
                         "the nominal description (default 12)")
    ap.add_argument("--workers", type=int, default=2,
                    help="rendering processes of the benchmark's own folders (default 2)")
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
        out["hard"] = hard_variant(workers=args.workers)
    if not args.no_outline:
        out["outline_mismatch"] = outline_mismatch(videos, results, n_trials=args.outline_trials,
                                                   workers=args.workers)  # fmt: skip
    if not args.no_unseen:
        out.update(unseen_tanks(args.unseen_seeds, args.unseen_trials, workers=args.workers))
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
