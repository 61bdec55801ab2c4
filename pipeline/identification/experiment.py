"""Experiments for identification: one trial's measured outputs plus its settings.

An :class:`Experiment` is what the grey-box estimator fits: the estimation stage's
Kalman states (``results/states/<trial_id>.csv``) of one trial, with the build (Ks),
the CPG phase lag xi and the *measured* tail-beat frequency the model is driven at.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from pipeline.contract import Sidecar, default_role, load_sidecar
from pipeline.io import PipelineError, read_csv
from pipeline.status import (
    TrialFailure,
    default_tracks_dir,
    upstream_failure,
    videos_without_sidecar,
)

OUTPUT_NAMES = ("vx", "vy", "x0", "y0", "v")
#: relative disagreement between the measured tail-beat frequency and the commanded one
#: (sidecar omega x the documented ratio) beyond which a trial is refused: the robots'
#: scatter is a few percent, a factor of 1.5 means the frequency estimate failed (e.g. a
#: track mostly lost) and the simulation would be driven at a wrong f
MAX_FREQUENCY_DISAGREEMENT = 0.5
#: Predict-only stretches (frames the Kalman filter did not measure, between measured
#: ones) longer than this, s, are not counted as measured in eq. (18): the smoother's
#: interpolation there is not a measurement.  Measured on five unseen virtual tanks
#: (states against truth, speed error rms): stretches of 1-5 frames 8 mm/s, 6-60
#: frames (up to 2 s) 12-15 mm/s, longer 45 mm/s -- as large as the model errors
#: table 5 is to judge (0.019-0.074 m/s); measured frames 4-5 mm/s.
MAX_UNMEASURED_S = 1.0


@dataclass
class Experiment:
    """Measured outputs of one trial and the settings its simulation needs.

    Attributes
    ----------
    trial_id, joint : names
    ks_gmm_per_deg : one spring's Ks (None = rigid)
    xi_deg : CPG phase lag
    tail_beat_frequency : measured f (Hz) the model is driven at
    t : (N,) sample times, s (t = 0 is the start from rest)
    outputs : name -> (N,) measured signal (vx, vy, x0, y0, v)
    stds : name -> (N,) standard deviation of each measured sample
    initial_pose : (x0, y0, theta0) at t = 0
    role : "identification" or "validation"
    omega : the robot's CPG setting (for reporting)
    heading : (N,) measured head heading theta0, rad, unwrapped (None when the states
        have none); not fitted, but the gap stage compares it with the model's
    measured : (N,) bool, False inside stretches the Kalman filter only predicted for
        longer than :data:`MAX_UNMEASURED_S` (None: every sample counts); eq. (18)
        leaves those out (the fit weights them by their std already)
    """

    trial_id: str
    joint: str
    ks_gmm_per_deg: float | None
    xi_deg: float
    tail_beat_frequency: float
    t: np.ndarray
    outputs: dict[str, np.ndarray]
    stds: dict[str, np.ndarray]
    initial_pose: tuple[float, float, float]
    role: str = "validation"
    omega: float = float("nan")
    extra: dict = field(default_factory=dict)
    heading: np.ndarray | None = None
    measured: np.ndarray | None = None

    @property
    def dt(self) -> float:
        return float(np.median(np.diff(self.t)))

    def regime(self) -> str:
        """Label of the trial's regime (build and phase lag), for leave-one-out splits."""
        return f"{self.joint}_xi{self.xi_deg:g}"


def _heading_from_track(x: np.ndarray, y: np.ndarray, t: np.ndarray) -> float:
    # the fish starts from rest along its heading: the direction of its first 2 s of
    # displacement is the heading to within the start-up yaw transient
    m = t <= t[0] + 2.0
    return math.atan2(y[m][-1] - y[m][0], x[m][-1] - x[m][0])


def _measured_heading(df: pd.DataFrame, t: np.ndarray) -> np.ndarray | None:
    """Unwrapped theta0 column, NaNs (lost frames) interpolated; None without one."""
    if "theta0" not in df:
        return None
    th = df.theta0.to_numpy(float)
    ok = np.isfinite(th)
    if ok.sum() < 2:
        return None
    return np.interp(t, t[ok], np.unwrap(th[ok]))


def measured_end(lost: np.ndarray) -> int:
    """Rows up to and including the last one the Kalman filter measured (``lost`` is
    the estimation stage's column); all of them when none was."""
    used = np.flatnonzero(~np.asarray(lost, dtype=bool))
    return int(used[-1]) + 1 if used.size else int(np.size(lost))


def _long_unmeasured(lost: np.ndarray, t: np.ndarray, max_s: float) -> np.ndarray:
    """True inside runs of ``lost`` samples spanning more than ``max_s`` seconds."""
    out = np.zeros(lost.size, dtype=bool)
    edges = np.flatnonzero(np.diff(np.r_[0, lost.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        # the stretch between the measured samples around it
        t0 = t[a - 1] if a > 0 else t[a]
        t1 = t[b] if b < t.size else t[b - 1]
        if t1 - t0 > max_s:
            out[a:b] = True
    return out


def experiment_from_frames(
    states: pd.DataFrame, sidecar: Sidecar, *, summary: dict | None = None, source: str = "",
    max_unmeasured_s: float = MAX_UNMEASURED_S,
    drive_frequency: Literal["phase_slope", "mean"] = "phase_slope",
) -> Experiment:
    """Build an experiment from a states table and its sidecar.

    Rows after the last measured one are dropped; inside predict-only stretches longer
    than ``max_unmeasured_s`` the experiment's ``measured`` mask is False (see
    :data:`MAX_UNMEASURED_S`).  Both need the estimation stage's ``lost`` column; a
    states table without one counts every row as measured.

    The model is driven at the summary's ``f_tail_drive`` (``drive_frequency=
    "phase_slope"``: the constant f whose phase follows the measured tail beat best,
    :func:`pipeline.estimation.tail_beat.drive_frequency`), or its ``f_tail_mean``
    (``"mean"``, or states made before the drive frequency existed); without a summary,
    the median of the ``f_tail`` column.
    """
    need = ["t", "x0", "y0", "vx", "vy", "x0_std", "y0_std", "vx_std", "vy_std"]
    missing = [c for c in need if c not in states]
    if missing:
        raise PipelineError(f"{source}: states lack column(s) {missing} (CONTRACT.md, "
                            "states); make them with the estimation stage (`make states`), "
                            "or add the columns if another tool made the file")
    df = states.dropna(subset=["vx", "vy"])
    lost = df["lost"].astype(bool).to_numpy() if "lost" in df else None
    if lost is not None:
        # After the last measurement the filter only predicts: the velocity there is the
        # last estimate carried on with the last estimated acceleration, its std growing
        # without bound (unseen virtual tanks: a robot hidden under a glare patch for the
        # last 1.6 s of a trial had Vy 0.27 m/s RMS off the truth there).  Not measured,
        # so not part of the experiment: eq. (18) and the steady speed (the last tail-beat
        # cycles) would judge the model against an extrapolation.  Leading rows stay
        # (the simulation starts from rest at t = 0, the initial pose is the first row's).
        end = measured_end(lost)
        df, lost = df.iloc[:end], lost[:end]
    if len(df) < 20:
        raise PipelineError(f"{source}: only {len(df)} valid state rows; the trial cannot "
                            "be used (check its tracks)")
    t = df.t.to_numpy(float)
    if np.any(np.diff(t) <= 0):
        raise PipelineError(f"{source}: time column not increasing (duplicate or "
                            "out-of-order rows); the tracks' t column must increase: check "
                            "the video's timestamps or the tool that made the file")
    f = None
    if summary:
        keys = ("f_tail_drive",) if drive_frequency == "phase_slope" else ()
        f = next((summary[k] for k in (*keys, "f_tail_mean", "tail_beat_frequency")
                  if summary.get(k)), None)
    if f is None and "f_tail" in df and np.isfinite(df.f_tail.to_numpy(float)).any():
        f = float(np.nanmedian(df.f_tail))
    if f is None or not math.isfinite(f) or f <= 0:
        why = ((summary or {}).get("tail_beat") or {}).get("reason")
        raise PipelineError(
            f"{source}: no tail-beat frequency" + (f" ({why})" if why else "") + "; the "
            "model cannot be driven without one and rerunning gives the same: the fin tip "
            "must be tracked in more frames (a longer video, or one where the fin is "
            "visible; check the trial's tracks xt, yt)")
    commanded = (summary or {}).get("commanded_frequency_hz")
    if commanded and abs(f / commanded - 1.0) > MAX_FREQUENCY_DISAGREEMENT:
        lost = (summary or {}).get("lost_fraction")
        why = f" ({100 * lost:.0f} % of the frames lost)" if lost else ""
        raise PipelineError(
            f"{source}: measured tail-beat frequency {f:.3g} Hz is far from the commanded "
            f"{commanded:.3g} Hz{why}; the model would be driven wrongly: check the "
            "trial's tracks, or fix omega in its sidecar")
    measured = None if lost is None else ~_long_unmeasured(lost, t, max_unmeasured_s)
    x, y = df.x0.to_numpy(float), df.y0.to_numpy(float)
    if "theta0" in df and np.isfinite(df.theta0.iloc[0]):
        theta = float(df.theta0.iloc[0])
    else:
        theta = _heading_from_track(x, y, t)
    vx, vy = df.vx.to_numpy(float), df.vy.to_numpy(float)
    speed = np.hypot(vx, vy)
    # std of the speed by first-order propagation
    sv = np.sqrt((vx * df.vx_std) ** 2 + (vy * df.vy_std) ** 2) / np.maximum(speed, 1e-3)
    outputs = {"vx": vx, "vy": vy, "x0": x, "y0": y, "v": speed}
    stds = {"vx": df.vx_std.to_numpy(float), "vy": df.vy_std.to_numpy(float),
            "x0": df.x0_std.to_numpy(float), "y0": df.y0_std.to_numpy(float),
            "v": np.asarray(sv, float)}
    return Experiment(
        heading=_measured_heading(df, t),
        trial_id=sidecar.trial_id,
        joint=sidecar.joint,
        ks_gmm_per_deg=sidecar.ks_gmm_per_deg,
        xi_deg=float(sidecar.xi_deg),
        tail_beat_frequency=float(f),
        t=t,
        outputs=outputs,
        stds=stds,
        initial_pose=(float(x[0]), float(y[0]), theta),
        role=default_role(sidecar),
        omega=float(sidecar.omega),
        extra={"calibration": sidecar.calibration.model_dump(),
               "tank_size_m": list(sidecar.tank_size_m),
               "role_given": sidecar.role is not None},
        measured=measured,
    )


def load_experiment(
    states_path: str | os.PathLike, sidecar_path: str | os.PathLike
) -> Experiment:
    """Read ``results/states/<id>.csv`` (+ its ``.json`` summary) and the sidecar."""
    states_path = Path(states_path)
    if not states_path.is_file():
        raise PipelineError(f"{states_path}: no states for this trial; its tracking or "
                            "estimation failed or has not run (`python -m pipeline status` "
                            "says which)")
    side = load_sidecar(sidecar_path)
    summary = None
    sj = states_path.with_suffix(".json")
    if sj.is_file():
        try:
            summary = json.loads(sj.read_text())
        except json.JSONDecodeError:
            summary = None
    return experiment_from_frames(read_csv(states_path), side, summary=summary,
                                  source=str(states_path))


def _failure(tid: str, stage: str, reason: str, sidecar: Sidecar | None = None
             ) -> TrialFailure:
    if sidecar is None:
        return TrialFailure(tid, stage, reason)
    return TrialFailure(tid, stage, reason, role=default_role(sidecar), joint=sidecar.joint,
                        omega=float(sidecar.omega), xi_deg=float(sidecar.xi_deg))


def load_trial(
    tid: str, states_dir: Path, videos_dir: Path, tracks_dir: Path | None
) -> Experiment | TrialFailure:
    """One trial's experiment, or the stage it failed at and why (see :mod:`pipeline.status`).

    Its states are used only when the trial's sidecar loads, neither its tracking nor its
    estimation recorded a failure, and the states are not older than the tracks and the
    sidecar they were made from.
    """
    side_path = videos_dir / f"{tid}.json"
    states = states_dir / f"{tid}.csv"
    if not side_path.is_file():
        video = videos_without_sidecar(videos_dir).get(tid, videos_dir / tid)
        return _failure(tid, "input", f"{video}: no sidecar; write {tid}.json next to it "
                                      "(see CONTRACT.md, 'Sidecar')")
    try:
        side = load_sidecar(side_path)
    except PipelineError as exc:
        if states.is_file():
            return _failure(tid, "stale", f"sidecar no longer loads: {exc} (its old states "
                                          "are not used)")
        return _failure(tid, "sidecar", str(exc))
    upstream = upstream_failure(tid, states_dir, tracks_dir, side_path)
    if upstream is not None:
        return _failure(tid, *upstream, side)
    try:
        return load_experiment(states, side_path)
    except PipelineError as exc:
        return _failure(tid, "experiment", str(exc), side)


def load_experiments(
    states_dir: str | os.PathLike,
    videos_dir: str | os.PathLike,
    trial_ids: list[str] | None = None,
    *,
    tracks_dir: str | os.PathLike | None | Literal["auto"] = "auto",
) -> tuple[list[Experiment], list[TrialFailure]]:
    """The experiments of the trials that pass and the failures of the others.

    Trials are the folder's sidecars and its videos without one (unless ``trial_ids``
    names them); each goes through :func:`load_trial`.  ``tracks_dir="auto"`` is the
    ``tracks`` folder next to ``states_dir`` when there is one (``R/states`` ->
    ``R/tracks``); None skips the tracks checks.
    """
    states_dir, videos_dir = Path(states_dir), Path(videos_dir)
    tracks = default_tracks_dir(states_dir) if tracks_dir == "auto" else tracks_dir
    tracks = None if tracks is None else Path(tracks)
    if trial_ids is None:
        trial_ids = sorted({p.stem for p in videos_dir.glob("*.json")
                            if not p.name.startswith(".")}
                           | set(videos_without_sidecar(videos_dir)))
    exps, failures = [], []
    for tid in trial_ids:
        got = load_trial(tid, states_dir, videos_dir, tracks)
        (failures if isinstance(got, TrialFailure) else exps).append(got)
    return exps, failures


def _regime_features(experiments: Sequence[Experiment]) -> np.ndarray:
    """Build (Ks rank), phase lag and frequency of each trial, each scaled to [0, 1]."""
    ks = [math.inf if e.ks_gmm_per_deg is None else e.ks_gmm_per_deg for e in experiments]
    levels = sorted(set(ks))
    cols = [[levels.index(k) for k in ks], [e.xi_deg for e in experiments],
            [e.tail_beat_frequency for e in experiments]]
    out = []
    for c in cols:
        c = np.asarray(c, float)
        span = c.max() - c.min()
        out.append((c - c.min()) / span if span > 0 else np.zeros_like(c))
    return np.stack(out, axis=1)


def spanning_trials(experiments: Sequence[Experiment], max_trials: int) -> list[Experiment]:
    """Up to ``max_trials`` trials that span the folder's regime, deterministically.

    The paper's trial (JN1, omega = 28, xi = 70) first when present, else the first
    trial; then, one at a time, the trial of a build not yet chosen, else of a (build,
    xi) pair not yet chosen, else the farthest (build rank, xi, frequency, each scaled to
    [0, 1]) from those chosen; ties go to the earlier trial id.  See
    docs/decisions/identification-trials.md.
    """
    exps = sorted(experiments, key=lambda e: e.trial_id)
    if len(exps) <= max_trials:
        return exps
    feats = _regime_features(exps)
    paper = [i for i, e in enumerate(exps) if e.role == "identification"
             and not e.extra.get("role_given")]
    chosen = [paper[0] if paper else 0]
    while len(chosen) < max_trials:
        builds = {exps[i].joint for i in chosen}
        regimes = {exps[i].regime() for i in chosen}
        best, best_key = None, None
        for i, e in enumerate(exps):
            if i in chosen:
                continue
            dist = float(np.min(np.linalg.norm(feats[chosen] - feats[i], axis=1)))
            key = (e.joint not in builds, e.regime() not in regimes, round(dist, 9))
            if best_key is None or key > best_key:
                best, best_key = i, key
        chosen.append(best)
    return [exps[i] for i in chosen]


def select_identification(
    experiments: list[Experiment], names: list[str] | None = None,
    failures: Sequence[TrialFailure] = (), *, selection: str = "role", max_trials: int = 6,
) -> tuple[list[Experiment], list[Experiment]]:
    """Split into (identification, validation) by ``names``, each trial's role, or a
    spanning set.

    ``selection="role"`` (or ``"paper"``): the sidecar roles, by default the paper's
    single trial; ``"span"``: the sidecars' explicit ``role: identification`` when any
    trial has one, else :func:`spanning_trials` (``max_trials``, and at most half the
    trials, at least one: the others are the held-out check's) anchored on the paper's
    trial, which must pass (as with ``"role"``).  An identification
    trial that failed upstream (``failures``, see :func:`load_experiments`) is left out;
    the split fails only when none passes.

    Raises
    ------
    PipelineError
        when no identification trial passes: the message names the ones that failed and
        why, or lists the available trials when there is none.
    """
    failed = {f.trial_id: f for f in failures}
    if names:
        ident = [e for e in experiments if e.trial_id in names]
        unknown = sorted(set(names) - {e.trial_id for e in ident} - set(failed))
        if unknown:
            avail = ", ".join(e.trial_id for e in experiments) or "none"
            raise PipelineError(f"identification trial(s) {unknown} have no states; available: "
                                f"{avail}")
        wanted = [failed[n] for n in names if n in failed]
    elif selection == "span" and not any(e.role == "identification" and e.extra.get("role_given")
                                         for e in experiments):
        pool = [e for e in experiments  # a sidecar's explicit "validation" is kept
                if not (e.extra.get("role_given") and e.role == "validation")]
        # the paper's trial anchors the set: without it (failed upstream, or absent) the
        # stage fails as with the single trial, naming the failures or the trials there are
        wanted = [f for f in failures if f.role in ("identification", None)]
        anchor = any(e.role == "identification" for e in experiments)
        # at least half the folder stays out, for the held-out check
        n_fit = min(max_trials, max(1, len(pool) // 2))
        ident = spanning_trials(pool, n_fit) if anchor else []
    elif selection in ("span", "role", "paper"):
        ident = [e for e in experiments if e.role == "identification"]
        wanted = [f for f in failures if f.role in ("identification", None)]
    else:
        raise ValueError(f"selection={selection!r}: use 'span', 'paper' or 'role'")
    if not ident and wanted:
        why = "; ".join(f"{f.trial_id}{'' if f.role else ' (role unknown)'} failed at "
                        f"{f.stage}: {f.reason}" for f in wanted)
        raise PipelineError(f"no identification trial passed: {why}; fix that trial (see its "
                            "reason) or name a passing one with --trials")
    if not ident:
        avail = ", ".join(e.trial_id for e in experiments) or "none"
        raise PipelineError(
            "no identification trial (JN1 omega=28 xi=70, or a sidecar with role "
            f"'identification'); available: {avail}; name one with --trials"
        )
    ids = {e.trial_id for e in ident}
    return ident, [e for e in experiments if e.trial_id not in ids]
