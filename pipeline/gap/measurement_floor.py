"""Measurement calibration: the gait-locked lines the folder's own measurement chain makes.

``python -m pipeline.gap.measurement_floor --videos V --out R/gap/measurement_floor.json``

The virtual tank renders a few short copies of the folder's trials -- the same build,
omega, xi and fps, each through its own sidecar's camera (the tank corners, the lens and
the video's resolution), both looks of the robot -- and the pipeline's own tracking and
estimation stages (the same commands as ``make``, with the same extra options) turn them
into states.  States minus truth after the start-up is the measurement chain's own error;
its line amplitudes at k f (k = 1..4, Vx and Vy; :func:`pipeline.gap.measurement.line_fit`)
per trial, their median, a high quantile and the maximum go to the JSON.  Its
``allowance`` (signal -> k -> m/s: the quantile) is what the gap diagnosis shrinks every
candidate's lines by (:func:`pipeline.gap.measurement.remove_measurement_lines`).

The pass reads the folder's sidecars and the videos' frame size only; it never reads the
folder's truth, tracks or states.  It re-runs when the tracker or the estimator changes
(Make), so a measurement with smaller lines gives a smaller allowance
(docs/decisions/gap-measurement-floor.md).
"""

from __future__ import annotations

import argparse
import math
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from pydantic import Field

from pipeline.io import PipelineError, atomic_write_json, provenance, read_csv
from pipeline.options import OptionGroup, StageOptions, add_options_arguments, options_from_args
from pipeline.synth.generate import RenderSettings

#: looks of the virtual tank's robot, alternated over the calibration trials
CALIBRATION_LOOKS = ("dark_on_light", "colour_on_blue")


class CalibrationOptions(OptionGroup):
    """How many virtual-tank trials, how long, and which statistic is the allowance."""

    n_trials: int = Field(8, ge=2, le=48, description=(
        "trials rendered: copies of a stratified subset of the folder's (build x xi, "
        "omegas spread; a smaller folder's trials copied again), looks alternated; 8 "
        "cover the four builds at both xi"))
    duration_s: float = Field(10.0, ge=5.0, le=60.0, description=(
        "length of each rendered trial, s: the lines are measured after the 3 s "
        "start-up; 7 s give 10-15 tail-beat cycles (at 6 s a half-second glare "
        "transient still leaked 4-5 mm/s into the Vx line at f)"))
    quantile: float = Field(0.9, gt=0.0, le=1.0, description=(
        "the allowance is this quantile of the trials' line amplitudes, per signal and "
        "harmonic (lines vary several-fold from trial to trial)"))
    margin: float = Field(1.0, ge=1.0, le=3.0, description=(
        "factor on the quantile (1 = the quantile itself)"))
    max_error_factor: float = Field(3.0, gt=1.0, description=(
        "a copy whose Vx or Vy error RMS exceeds this multiple of the median copy's lost "
        "the robot (a flip, a long glare) and is left out of the statistics: a tracking "
        "failure is no gait-locked line (the diagnosis leaves such trials out by their "
        "std, pipeline.gap.metrics.unreliable_trials)"))
    seed: int = Field(0, ge=0, description="seed of the rendered trials")


class MeasurementFloorOptions(StageOptions):
    """All options of the measurement calibration pass."""

    calibration: CalibrationOptions = CalibrationOptions()


# ----------------------------------------------------------------------------- folder
def _video_of(videos: Path, tid: str) -> Path | None:
    from pipeline.contract import VIDEO_SUFFIXES

    for p in sorted(videos.glob(f"{tid}.*")):
        if p.suffix.lower() in VIDEO_SUFFIXES:
            return p
    return None


def _frame_size(video: Path | None) -> tuple[int, int] | None:
    if video is None:
        return None
    import cv2

    cap = cv2.VideoCapture(str(video))
    try:
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    return (w, h) if w > 0 and h > 0 else None


def folder_trials(videos: Path, frame_size: tuple[int, int] | None = None
                  ) -> list[SimpleNamespace]:
    """The folder's trials with a valid sidecar and a readable video size.

    ``frame_size``: (width, height) of every video, for a folder of sidecars alone.
    """
    from pipeline.contract import load_sidecar

    out = []
    for p in sorted(videos.glob("*.json")):
        try:
            side = load_sidecar(p)
        except PipelineError:
            continue  # the preflight reports it; the calibration uses the others
        size = frame_size or _frame_size(_video_of(videos, side.trial_id))
        if size is None:
            continue
        out.append(SimpleNamespace(trial_id=side.trial_id, joint=side.joint,
                                   xi_deg=float(side.xi_deg), omega=float(side.omega),
                                   tail_beat_frequency=float(side.omega), role=side.role,
                                   sidecar=side, size=size))
    return out


def sidecar_camera(side: Any, width: int, height: int):
    """The :class:`pipeline.camera.PinholeCamera` a sidecar describes, at the video's size.

    With a camera matrix: its intrinsics and lens, the pose from the four tank corners
    (``cv2.solvePnP`` on the undistorted corners).  Without one (a homography or corners
    alone): the virtual tank's nominal camera at that resolution.
    """
    import cv2

    from pipeline.camera import PinholeCamera

    cal = side.calibration
    L, W = map(float, side.tank_size_m)
    if cal.camera_matrix is None or cal.tank_corners_px is None:
        return PinholeCamera.default(width, height, tank_size_m=(L, W))
    K = np.asarray(cal.camera_matrix, float)
    dist = np.zeros(5)
    dc = np.asarray(cal.dist_coeffs or [], float)[:5]
    dist[: dc.size] = dc
    world = np.array([[0, 0, 0], [L, 0, 0], [L, W, 0], [0, W, 0]], float)
    img = np.asarray(cal.tank_corners_px, float).reshape(4, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(world, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return PinholeCamera.default(width, height, tank_size_m=(L, W))
    R = cv2.Rodrigues(rvec)[0]
    centre = -R.T @ tvec.ravel()
    return PinholeCamera(width=int(width), height=int(height), fx=float(K[0, 0]),
                         fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), dist=dist,
                         R=R, centre=centre, tank_size_m=(L, W))


@dataclass(frozen=True)
class SidecarRenderSettings(RenderSettings):
    """Render settings whose camera is a given one (the folder trial's own)."""

    sidecar_camera: Any = field(default=None, compare=False)

    def camera(self):
        return self.sidecar_camera if self.sidecar_camera is not None else super().camera()


def calibration_plan(trials: Sequence[SimpleNamespace], options: CalibrationOptions
                     ) -> list[tuple[Any, SimpleNamespace]]:
    """(TrialSpec, folder trial) pairs of the virtual-tank copies to render.

    A stratified subset of the folder's trials (:func:`pipeline.gap.diagnose.select_trials`:
    build x xi, omegas spread); a folder with fewer trials than ``options.n_trials`` has
    each copied again (another seed, the other look), so a small folder is calibrated
    on as many trials as a large one.  Looks alternate over the copies.
    """
    from pipeline.gap.diagnose import select_trials
    from pipeline.synth.trials import TrialSpec

    picks = [trials[i] for i in select_trials(trials, options.n_trials)]
    plan = []
    for k in range(options.n_trials):
        i, rnd = k % len(picks), k // len(picks)
        tr = picks[i]
        plan.append((TrialSpec(trial_id=f"cal{k:02d}_{tr.trial_id}", joint=tr.joint,
                               omega=tr.omega, xi_deg=tr.xi_deg,
                               seed=7907 * (options.seed + 1) + 31 * k,
                               look=CALIBRATION_LOOKS[(i + rnd) % len(CALIBRATION_LOOKS)]), tr))
    return plan


# ----------------------------------------------------------------------------- one trial
def _run(cmd: list[str]) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise RuntimeError(f"{' '.join(cmd[1:3])}: {tail}")


def calibrate_trial(spec: Any, trial: SimpleNamespace, work: Path, *, duration_s: float,
                    vision_args: Sequence[str] = (), estimation_args: Sequence[str] = ()
                    ) -> dict[str, Any]:
    """Render one copy of ``trial``, track and estimate it, measure its lines.

    Returns the trial's record: its settings, look and per signal the line amplitudes
    (``"k"`` -> m/s), or ``"error"``.
    """
    from pipeline.gap.measurement import LINE_SIGNALS, line_amplitudes
    from pipeline.identification.experiment import load_experiments
    from pipeline.synth.generate import make_trial

    rec: dict[str, Any] = {"copy_of": trial.trial_id, "joint": spec.joint, "omega": spec.omega,
                           "xi_deg": spec.xi_deg, "look": spec.look,
                           "frame_size": list(trial.size)}
    d = work / spec.trial_id
    d.mkdir(parents=True, exist_ok=True)
    try:
        w, h = trial.size
        fps = float(trial.sidecar.fps or 30.0)
        settings = SidecarRenderSettings(
            width=w, height=h, fps=fps, swim_depth_m=trial.sidecar.calibration.swim_depth_m,
            sidecar_camera=sidecar_camera(trial.sidecar, w, h))
        t0 = time.perf_counter()
        make_trial(spec, d, settings=settings, max_duration_s=duration_s)
        t1 = time.perf_counter()
        py = sys.executable
        _run([py, "-m", "pipeline.vision", "--videos", str(d), "--out", str(d / "tracks"),
              *vision_args])
        t2 = time.perf_counter()
        _run([py, "-m", "pipeline.estimation", "--tracks", str(d / "tracks"), "--videos",
              str(d), "--out", str(d / "states"), *estimation_args])
        rec["seconds"] = {"render": t1 - t0, "tracks": t2 - t1,
                          "states": time.perf_counter() - t2}
        exps, fails = load_experiments(d / "states", d)
        if not exps:
            raise RuntimeError(f"states not usable: {fails[0] if fails else 'none written'}")
        e = exps[0]
        truth = read_csv(d / "truth" / f"{spec.trial_id}.csv")
        tt = truth.t.to_numpy(float)
        rec["tail_beat_frequency"] = e.tail_beat_frequency
        rec["duration_s"] = float(e.t[-1] - e.t[0])
        for s in LINE_SIGNALS:
            err = e.outputs[s] - np.interp(e.t, tt, truth[s].to_numpy(float))
            amps = line_amplitudes(e.t, e.tail_beat_frequency, err)
            rec[s] = {str(k): a for k, a in amps.items()}
            rec[f"{s}_rms"] = float(np.sqrt(np.nanmean(err ** 2)))
            rec[f"{s}_std_rms"] = float(np.sqrt(np.nanmean(np.asarray(e.stds[s]) ** 2)))
    except (RuntimeError, PipelineError, OSError, ValueError) as exc:
        rec["error"] = str(exc)
    return rec


def _flag_failures(per: dict[str, dict[str, Any]], factor: float) -> None:
    """Mark the copies whose error RMS is far above the median copy's (``left_out``)."""
    ok = [r for r in per.values() if "error" not in r]
    if len(ok) < 3:
        return
    for s in ("vx", "vy"):
        med = float(np.median([r[f"{s}_rms"] for r in ok]))
        for r in ok:
            if r[f"{s}_rms"] > factor * med and "left_out" not in r:
                r["left_out"] = (f"{s} error RMS {1e3 * r[f'{s}_rms']:.1f} mm/s is over "
                                 f"{factor:g}x the median copy's {1e3 * med:.1f}: the tracker "
                                 "lost the robot, no gait-locked line")


def _calibrate_job(args) -> dict[str, Any]:
    spec, trial, work, duration_s, vision_args, estimation_args = args
    return calibrate_trial(spec, trial, work, duration_s=duration_s, vision_args=vision_args,
                           estimation_args=estimation_args)


# ----------------------------------------------------------------------------- the pass
def measurement_floor(videos: str | Path, *, options: MeasurementFloorOptions | None = None,
                      workers: int = 2, vision_args: Sequence[str] = (),
                      estimation_args: Sequence[str] = (), keep: str | Path | None = None,
                      frame_size: tuple[int, int] | None = None) -> dict[str, Any]:
    """The calibration pass on the folder ``videos``; returns the JSON's content.

    ``frame_size``: the videos' (width, height) when the folder holds sidecars alone.

    Raises
    ------
    PipelineError
        when the folder has no trial with a valid sidecar and a readable video, or no
        rendered trial gave states.
    """
    from pipeline.gap.measurement import LINE_HARMONICS, LINE_SIGNALS, line_statistics

    t0 = time.perf_counter()
    co = (options or MeasurementFloorOptions()).calibration
    videos = Path(videos)
    trials = folder_trials(videos, frame_size)
    if not trials:
        raise PipelineError(f"{videos}: no trial with a valid sidecar and a readable video; "
                            "run `make check` to see why")
    plan = calibration_plan(trials, co)
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="measurement_floor_"))
    try:
        jobs = [(spec, tr, work, co.duration_s, tuple(vision_args), tuple(estimation_args))
                for spec, tr in plan]
        if workers > 1 and len(jobs) > 1:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                recs = list(pool.map(_calibrate_job, jobs))
        else:
            recs = [_calibrate_job(j) for j in jobs]
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    per = {spec.trial_id: r for (spec, _), r in zip(plan, recs, strict=True)}
    _flag_failures(per, co.max_error_factor)
    good = {t: {s: {int(k): v for k, v in r[s].items()} for s in LINE_SIGNALS if s in r}
            for t, r in per.items() if "error" not in r and "left_out" not in r}
    if not good:
        first = next(iter(per.values()), {}).get("error", "no trial")
        raise PipelineError(f"{videos}: the measurement calibration made no usable states "
                            f"({first}); check that the tracking stage runs on this folder")
    stats = line_statistics(good, quantile=co.quantile)
    allowance = {s: {str(k): co.margin * stats[s][str(k)]["quantile"] for k in LINE_HARMONICS}
                 for s in LINE_SIGNALS}
    return {
        "what": ("amplitude (RMS x sqrt 2) of the measurement chain's own lines at k x the "
                 "tail-beat frequency: states minus truth of virtual-tank copies of this "
                 "folder's trials, after the start-up; m/s"),
        "allowance": allowance,
        "allowance_rule": f"{co.quantile:g} quantile over the trials x {co.margin:g}",
        "statistics": stats,
        "trials": per,
        "n_trials": len(per), "n_usable": len(good),
        "vision_args": list(vision_args), "estimation_args": list(estimation_args),
        "options": (options or MeasurementFloorOptions()).to_dict(),
        "seconds": time.perf_counter() - t0,
    }


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.gap.measurement_floor",
        description=("Measurement calibration of the gap diagnosis: render short "
                     "virtual-tank copies of a folder's trials (its cameras, resolution, "
                     "fps, builds and settings), run the tracking and estimation stages on "
                     "them and measure the lines their states carry at the tail-beat "
                     "harmonics against the truth. Never reads the folder's truth."))
    ap.add_argument("--videos", default="videos", help="the contract folder (sidecars, videos)")
    ap.add_argument("--out", default="results/gap/measurement_floor.json", help="output JSON")
    ap.add_argument("--workers", type=int, default=2, help="trials in parallel")
    ap.add_argument("--vision-args", default="",
                    help="extra options of the tracking stage (as make's VISION_ARGS)")
    ap.add_argument("--estimation-args", default="",
                    help="extra options of the estimation stage (as ESTIMATION_ARGS)")
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="render into DIR and keep it (videos, tracks, states, truth)")
    add_options_arguments(ap)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        opts = options_from_args(MeasurementFloorOptions, args)
        if opts is None:  # --print-options
            return 0
        d = measurement_floor(args.videos, options=opts, workers=args.workers,
                              vision_args=shlex.split(args.vision_args),
                              estimation_args=shlex.split(args.estimation_args),
                              keep=args.keep)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    d["provenance"] = provenance([], options=d.pop("options"))
    atomic_write_json(args.out, d)
    al = d["allowance"]
    print(f"{args.out}: {d['n_usable']}/{d['n_trials']} trials in {d['seconds']:.0f} s; "
          "allowance mm/s " + "; ".join(
              f"{s} " + " ".join(f"{k}f {1e3 * v:.2f}" for k, v in al[s].items()
                                 if math.isfinite(v)) for s in al))
    for t, r in d["trials"].items():
        if "error" in r or "left_out" in r:
            print(f"warning: {t}: {r.get('error') or r['left_out']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
