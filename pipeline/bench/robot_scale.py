"""Scaled-robot benchmark -> ``results/bench/robot_scale.json``.

The paper's robot scaled to other body lengths, dynamically similar (geometry and
springs, :meth:`pipeline.robot.RobotDescription.scaled` with ``springs=True``: it swims
the same body lengths per tail beat; default 0.3 m and 1.0 m), goes through
the virtual tank (``--quick`` folders: 3 trials of 3 s at 640x512, the robot's
``robot.yaml`` beside the videos) and the tracker; every folder's tracks are compared
with its truth.  Errors are relative to the body length, so that a robot drawn and
tracked from its own description is measured as well as the default:

* ``position_error_bl`` -- RMS distance of the tracked head-link CM from the truth over
  the ``ok`` frames, in body lengths (median and max over the trials);
* ``ok_fraction`` -- ``ok`` frames over decoded frames (min over the trials);
* ``heading_error_deg`` -- RMS of the heading's error over the ``ok`` frames.

Goal: each scaled folder's ``position_error_bl`` (median over its trials) within 1.5x
the default's, and its smallest ``ok_fraction`` at most 0.1 below the default's.

The folders are 1280x1024 by default (the default folders' camera): at the ``--quick``
640x512 a 0.3 m robot is 6 px wide, below what the tracker resolves (the paper's robot
there is 11 px wide, the smallest the tracker is tuned for).
"""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.io import atomic_write_json, provenance, read_csv
from pipeline.robot import default_robot
from pipeline.synth.generate import RenderSettings, make_folder
from pipeline.synth.trials import quick_trials

GOAL_RATIO = 1.5
GOAL_OK_FRACTION_DROP = 0.1


def _trial_errors(tr: pd.DataFrame, truth: Path, body_length: float) -> dict[str, float]:
    """Errors of one trial's track against its truth (``ok`` frames)."""
    tt = read_csv(truth)
    n = min(len(tr), len(tt))
    tr, tt = tr.iloc[:n], tt.iloc[:n]
    ok = (tr.quality == "ok").to_numpy()
    d = np.hypot(tr.x0 - tt.x0, tr.y0 - tt.y0).to_numpy()[ok]
    dth = np.angle(np.exp(1j * (tr.theta0 - tt.theta0).to_numpy()[ok]))
    rms = float(np.sqrt(np.mean(d**2))) if d.size else math.nan
    return {"position_rms_m": rms, "position_error_bl": rms / body_length,
            "heading_error_deg": float(np.degrees(np.sqrt(np.mean(dth**2)))) if d.size
            else math.nan, "ok_fraction": float(ok.mean()) if n else 0.0,
            "frames": int(n)}  # fmt: skip


def measure_folder(length_m: float | None, root: Path, *, seed: int = 0, workers: int = 2,
                   size: tuple[int, int] = (1280, 1024)) -> dict:  # fmt: skip
    """Render, track and score one ``--quick`` folder of the robot scaled to ``length_m``
    (None: the default robot)."""
    from pipeline.vision import track_video

    base = default_robot()
    robot = (None if length_m is None
             else base.scaled(length_m / base.body_length_m, springs=True))
    name = "default" if robot is None else f"L{length_m:g}"
    videos = root / name
    make_folder(quick_trials(seed=seed), videos,
                settings=RenderSettings(width=size[0], height=size[1]), workers=workers,
                max_duration_s=3.0, progress=False, robot=robot)
    body_length = (robot or base).body_length_m
    trials = {}
    for video in sorted(videos.glob("*.mp4")):
        tid = video.stem
        res = track_video(video, videos / f"{tid}.json")
        trials[tid] = _trial_errors(res.tracks, videos / "truth" / f"{tid}.csv", body_length)
        trials[tid]["flag_counts"] = {q: int(c) for q, c in
                                      res.tracks.quality.value_counts().items()}
    pos = [t["position_error_bl"] for t in trials.values()]
    return {"body_length_m": body_length, "trials": trials,
            "position_error_bl": {"median": float(np.median(pos)), "max": float(np.max(pos))},
            "ok_fraction_min": float(min(t["ok_fraction"] for t in trials.values())),
            "heading_error_deg_median": float(np.median(
                [t["heading_error_deg"] for t in trials.values()]))}  # fmt: skip


def run(lengths: Sequence[float] = (0.3, 1.0), *, seed: int = 0, workers: int = 2,
        keep: str | None = None, size: tuple[int, int] = (1280, 1024)) -> dict:  # fmt: skip
    """Measure the default and every scaled folder (in ``keep``, else a temporary folder)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(keep or tmp)
        out = {"default": measure_folder(None, root, seed=seed, workers=workers, size=size)}
        for length in lengths:
            out[f"L{length:g}"] = measure_folder(length, root, seed=seed, workers=workers,
                                                 size=size)
    ref = out["default"]["position_error_bl"]["median"]
    ok_ref = out["default"]["ok_fraction_min"]
    ratios = {k: v["position_error_bl"]["median"] / ref for k, v in out.items() if k != "default"}
    return {"folders": out, "position_error_ratio": ratios,
            "goals": {"position_error_ratio": GOAL_RATIO,
                      "ok_fraction_drop": GOAL_OK_FRACTION_DROP},
            "pass": {k: bool(r <= GOAL_RATIO and out[k]["ok_fraction_min"]
                             >= ok_ref - GOAL_OK_FRACTION_DROP)
                     for k, r in ratios.items()},
            "frame_size": list(size),
            "provenance": provenance(lengths=list(lengths), seed=seed,
                                     frame_size=list(size))}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.bench.robot_scale",
        description="Scaled-robot benchmark: the paper's robot scaled to other body lengths "
                    "through the virtual tank and the tracker; position errors relative to "
                    "the body length against the default robot's (goal: within 1.5x).")
    ap.add_argument("--out", default="results/bench/robot_scale.json")
    ap.add_argument("--lengths", default="0.3,1.0", help="body lengths, m (comma list)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--size", default="1280x1024",
                    help="frame size WxH (default: the default folders' 1280x1024)")
    ap.add_argument("--keep", default=None,
                    help="keep the folders and tracks here (default: a temporary folder)")
    args = ap.parse_args(argv)
    res = run([float(v) for v in args.lengths.split(",")], seed=args.seed,
              workers=args.workers, keep=args.keep,
              size=tuple(int(v) for v in args.size.lower().split("x")))
    atomic_write_json(args.out, res)
    for k, v in res["folders"].items():
        print(f"{k}: {v['body_length_m']:.3f} m, position {v['position_error_bl']['median']:.2e} "
              f"BL (max {v['position_error_bl']['max']:.2e}), ok >= {v['ok_fraction_min']:.2f}, "
              f"heading {v['heading_error_deg_median']:.2f} deg")
    print(f"ratios to the default: {res['position_error_ratio']}; pass: {res['pass']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
