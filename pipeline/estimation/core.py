"""Estimation of one trial: tracks in, Kalman states out (pure, no file I/O).

:func:`estimate_trial` takes the tracking stage's table (contract:
``results/tracks/<trial_id>.csv``: ``t, x0, y0, theta0, xt, yt, quality``) and returns
the smoothed states (contract: ``results/states/<trial_id>.csv``) and a summary:

1. validation (:func:`validate_tracks`): columns, numeric values, finite strictly
   increasing ``t``, known quality flags, enough usable frames;
2. tail beat (:mod:`pipeline.estimation.tail_beat`): fin-tip lateral motion in the
   head frame -> EKF/UKF on (phase, f, A, c), smoothed ``f_tail(t)`` and std, checked
   against the Welch peak and the commanded frequency;
3. head CM (:mod:`pipeline.estimation.position_filter`): maximum-likelihood noise,
   filterpy Kalman filter + RTS smoother with a constant-acceleration model plus
   phasors turning at ``f_tail``, ``2 f_tail`` (and ``3f`` when the data call for
   it; a tail phase the fin tips do not pin has its frequency fitted to the head's
   sway, flag ``tail_phase_not_locked``), noise per body axis, the phasors a symmetric gait does
   not move the head with read out as tracking error; a still head at the start marks
   a start from rest (tail-envelope ramp, rest prior); ``vx, vy`` with std; NIS
   consistency.

A frame is a *measurement* for the position filter when ``quality == "ok"`` and
``x0, y0`` are finite; for the tail-beat filter when in addition ``theta0, xt, yt`` are
finite.  All other frames are predict-only steps (never fed as NaN) and are reported
as ``lost``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from pipeline.contract import QUALITY_FLAGS, TRACK_COLUMNS
from pipeline.estimation._threads import limit_blas_threads
from pipeline.estimation.joints import joint_motion
from pipeline.estimation.options import DEFAULTS, EstimationOptions
from pipeline.estimation.position_filter import PositionEstimate, estimate_positions
from pipeline.estimation.position_model import starts_at_rest
from pipeline.estimation.tail_beat import TailBeatEstimate, drive_frequency, estimate_tail_beat
from pipeline.estimation.tail_signal import lateral_displacement
from pipeline.io import PipelineError

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

#: Output columns after the contract's :data:`~pipeline.contract.STATE_COLUMNS`.
EXTRA_COLUMNS = (
    "ax", "ay", "ax_std", "ay_std", "theta0", "quality", "lost", "rejected", "nis",
    "f_tail_flag",
)
#: measured joint angles passed through from the tracks when the tracker fitted them
JOINT_COLUMNS = ("phi1", "phi2", "phi3")


@dataclass
class EstimationResult:
    """Result of :func:`estimate_trial`.

    Attributes
    ----------
    states : pandas.DataFrame
        one row per input frame: :data:`STATE_COLUMNS` then :data:`EXTRA_COLUMNS`.
        ``theta0`` and ``quality`` are passed through from the tracks (unfiltered);
        ``lost`` marks predict-only frames (no usable measurement, or ``rejected`` by
        the outlier gate); ``nis`` is the position filter's 2-dof NIS (NaN where
        there was no update or during the burn-in); ``f_tail_flag`` marks frames where
        f_tail disagrees with the Welch peak or the commanded frequency.
    summary : dict
        JSON-ready per-trial summary (noise estimates, NIS statistics and verdict,
        lost-frame count, f_tail mean/std, Welch peak, commanded frequency, flags).
    position : PositionEstimate
        full position-filter output.
    tail : TailBeatEstimate
        full tail-beat output.
    """

    states: pd.DataFrame
    summary: dict[str, Any]
    position: PositionEstimate
    tail: TailBeatEstimate
    extra: dict[str, Any] = field(default_factory=dict)

    def to_pandas(self) -> pd.DataFrame:
        """The states table (a copy)."""
        return self.states.copy()

    def plot(self, *, title: str | None = None) -> Figure:
        """Figure of vx, vy with 2-sigma bands (lost frames shaded) and f_tail.

        Returns
        -------
        matplotlib.figure.Figure
            built without pyplot (no display backend needed); save with
            ``fig.savefig(path)``.
        """
        from matplotlib.figure import Figure

        s = self.states
        t = s["t"].to_numpy()
        fig = Figure(figsize=(9, 7), constrained_layout=True)
        axes = fig.subplots(3, 1, sharex=True)
        lost = s["lost"].to_numpy(bool)
        for ax, col, label in (
            (axes[0], "vx", "$V_x$ (m/s)"),
            (axes[1], "vy", "$V_y$ (m/s)"),
            (axes[2], "f_tail", "$f_{tail}$ (Hz)"),
        ):
            m = s[col].to_numpy(float)
            sd = s[f"{col}_std"].to_numpy(float)
            ax.fill_between(t, m - 2 * sd, m + 2 * sd, color="C0", alpha=0.3, lw=0,
                            label="±2σ")
            ax.plot(t, m, color="C0", lw=1.0, label=col)
            if lost.any():
                lo, hi = np.nanmin(m - 2 * sd), np.nanmax(m + 2 * sd)
                if np.isfinite(lo) and np.isfinite(hi):
                    ax.fill_between(t, lo, hi, where=lost, color="0.6", alpha=0.3, lw=0,
                                    step="mid", label="lost")
            ax.set_ylabel(label)
        tb = self.summary.get("tail_beat", {})
        for ref, style, name in (
            (tb.get("welch_peak_hz"), "--", "Welch peak"),
            (tb.get("commanded_hz"), ":", "commanded"),
        ):
            if ref is not None and np.isfinite(ref):
                axes[2].axhline(ref, color="k", ls=style, lw=0.8, label=name)
        if s["f_tail_flag"].any():
            axes[2].plot(t[s["f_tail_flag"]], s["f_tail"][s["f_tail_flag"]], "r.", ms=2,
                         label="flagged")
        for ax in axes:
            ax.legend(loc="upper right", fontsize=7, ncol=4)
        axes[-1].set_xlabel("t (s)")
        fig.suptitle(title or str(self.summary.get("trial_id") or "estimation"))
        return fig


# --------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------
def _checked_quality(q: pd.Series, source: str, fix_track: str) -> pd.Series:
    """The quality column as str, stripped when needed; one-line error on a missing or
    unknown flag."""
    if q.isna().any():
        row = int(np.flatnonzero(q.isna().to_numpy())[0])
        raise PipelineError(
            f"{source}: column quality is empty (data row {row + 1}); expected one of "
            f"{', '.join(QUALITY_FLAGS)}; fix: {fix_track}"
        )
    q = q.astype(str)
    if not q.isin(QUALITY_FLAGS).all():
        q = q.str.strip()
    unknown = sorted(set(q.unique()) - set(QUALITY_FLAGS))
    if unknown:
        raise PipelineError(
            f"{source}: unknown quality flag(s) {unknown}; expected one of "
            f"{', '.join(QUALITY_FLAGS)}; fix: {fix_track}"
        )
    return q


def validate_tracks(
    tracks: pd.DataFrame,
    *,
    source: str = "tracks",
    min_ok_frames: int = DEFAULTS.measurements.min_ok_frames,
    min_ok_fraction: float = DEFAULTS.measurements.min_ok_fraction,
) -> pd.DataFrame:
    """Check a tracks table against the contract and return a cleaned copy.

    Parameters
    ----------
    tracks : pandas.DataFrame
        the tracking stage's table.
    source : str
        name used in error messages (the file path).
    min_ok_frames, min_ok_fraction : int, float
        minimum number and fraction of frames with ``quality == "ok"`` and finite
        ``x0, y0``.

    Returns
    -------
    pandas.DataFrame
        numeric columns as float, ``quality`` as str, index reset.

    Raises
    ------
    PipelineError
        one line naming ``source``, the problem and the fix: empty table, missing
        columns, non-numeric values, NaN/inf in ``t``, infinite coordinates,
        non-increasing ``t``, unknown or missing quality flags, too few usable frames.
    """
    fix_track = "re-run the tracking stage (python -m pipeline.vision) for this trial"
    if tracks is None or len(tracks) == 0:
        raise PipelineError(f"{source}: the tracks table has no rows; fix: {fix_track}")
    missing = [c for c in TRACK_COLUMNS if c not in tracks.columns]
    if missing:
        raise PipelineError(
            f"{source}: missing column(s) {', '.join(missing)} (need {', '.join(TRACK_COLUMNS)});"
            f" fix: {fix_track}"
        )
    df = tracks.loc[:, list(TRACK_COLUMNS)].reset_index(drop=True).copy()
    for col in TRACK_COLUMNS[:-1]:
        if pd.api.types.is_float_dtype(df[col]) or pd.api.types.is_integer_dtype(df[col]):
            df[col] = df[col].astype(float)
            continue
        values = pd.to_numeric(df[col], errors="coerce")
        bad = values.isna() & df[col].notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise PipelineError(
                f"{source}: column {col} has a non-numeric value {df[col].iloc[row]!r} "
                f"(data row {row + 1}); fix: {fix_track}"
            )
        df[col] = values.astype(float)
    t = df["t"].to_numpy()
    if not np.isfinite(t).all():
        row = int(np.flatnonzero(~np.isfinite(t))[0])
        raise PipelineError(
            f"{source}: column t has NaN/inf (data row {row + 1}); every frame needs a time; "
            f"fix: {fix_track}"
        )
    if len(t) > 1 and not (np.diff(t) > 0).all():
        row = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise PipelineError(
            f"{source}: t is not strictly increasing (data row {row + 1}: "
            f"{t[row - 1]!r} -> {t[row]!r}); fix: sort by t and drop duplicate frames, "
            f"or {fix_track}"
        )
    coords = df[["x0", "y0", "theta0", "xt", "yt"]].to_numpy()
    if np.isinf(coords).any():
        raise PipelineError(
            f"{source}: infinite coordinate values; write NaN and a quality flag for "
            f"frames without a measurement; fix: {fix_track}"
        )
    df["quality"] = _checked_quality(df["quality"], source, fix_track)
    n = len(df)
    q = df["quality"]
    n_ok = int(((q == "ok") & np.isfinite(df["x0"]) & np.isfinite(df["y0"])).sum())
    need = max(min_ok_frames, int(np.ceil(min_ok_fraction * n)))
    if n_ok < need:
        raise PipelineError(
            f"{source}: only {n_ok} of {n} frames have quality 'ok' and finite x0, y0 "
            f"(need >= {min_ok_frames} and >= {min_ok_fraction:.0%}); fix: check the video "
            f"and calibration and {fix_track}"
        )
    return df


# --------------------------------------------------------------------------------------
# estimation
# --------------------------------------------------------------------------------------
def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """Length and start of the longest run of True in ``mask``."""
    best, start, run, run_start = 0, -1, 0, 0
    for i, v in enumerate(mask):
        if v:
            if run == 0:
                run_start = i
            run += 1
            if run > best:
                best, start = run, run_start
        else:
            run = 0
    return best, start


def estimate_trial(
    tracks: pd.DataFrame,
    *,
    commanded_frequency: float | None = None,
    trial_id: str | None = None,
    source: str | None = None,
    options: EstimationOptions | None = None,
    blas_threads: int | None = 1,
) -> EstimationResult:
    """Estimate the states of one trial from its tracks.

    Parameters
    ----------
    tracks : pandas.DataFrame
        ``t, x0, y0, theta0, xt, yt, quality`` (contract).
    commanded_frequency : float, optional
        commanded tail-beat frequency, Hz (sidecar ``omega`` times
        ``FishParams().conventions.omega_to_frequency_ratio``), for the cross-check.
    trial_id : str, optional
        recorded in the summary.
    source : str, optional
        name of the input used in error messages (default: the trial id).
    options : EstimationOptions, optional
        the stage's options (default :data:`~pipeline.estimation.options.DEFAULTS`):
        noise bounds or fixed values (:class:`~pipeline.estimation.options.NoiseSpec`),
        priors, harmonics (``n_harm`` None: 2 or 3 per trial,
        :func:`pipeline.estimation.position_noise.select_harmonics`), tail-beat filter
        and tolerance, which frames are measurements.
    blas_threads : int or None
        OpenBLAS threads while estimating (``None``: leave the process setting);
        one is fastest for these small matrices (see :mod:`._threads`).

    Returns
    -------
    EstimationResult

    Raises
    ------
    PipelineError
        invalid tracks (see :func:`validate_tracks`).
    """
    with limit_blas_threads(blas_threads):
        return _estimate_trial(tracks, commanded_frequency=commanded_frequency,
                               trial_id=trial_id, source=source,
                               options=options or DEFAULTS)


def _near_reflection(quality: np.ndarray, t: np.ndarray, guard_s: float,
                     recovered: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Frames within ``guard_s`` of a ``reflection`` frame (those frames excluded).

    Glare moves over the robot gradually: the tracker flags a frame once the silhouette
    is visibly cut or grown, but the frames just before and after are already partly
    affected (mm-level errors that a smoother turns into cm/s velocity errors at the
    edge of the gap).  They are used as predict-only steps, like the flagged ones.
    ``recovered`` marks frames whose pose the tracker recovered under glare (tracks
    column ``pose_fit``): they are used, but their measured neighbours are as suspect
    as those of a flagged frame, so they are guarded the same way.
    """
    refl = quality == "reflection"
    if recovered is not None:
        refl = refl | recovered
    out = np.zeros(len(quality), bool)
    if guard_s <= 0 or not refl.any():
        return out
    idx = np.flatnonzero(refl)
    # nearest flagged frame before and after each frame, in time
    j = np.searchsorted(t[idx], t)
    before = np.where(j > 0, t - t[idx[np.maximum(j - 1, 0)]], np.inf)
    after = np.where(j < idx.size, t[idx[np.minimum(j, idx.size - 1)]] - t, np.inf)
    out = (np.minimum(before, after) <= guard_s + 1e-9) & ~refl
    return out


def _flags(pos: PositionEstimate, tail: TailBeatEstimate, tail_summary: dict[str, Any],
           lost_fraction: float, nan_in_ok: int) -> list[str]:  # fmt: skip
    """The summary's warning flags: filter consistency, fits, lost frames, tail beat."""
    nis = pos.nis_stats
    flags: list[str] = []
    if not nis["consistent"]:
        flags.append("nis_inconsistent")
    p_white = nis.get("whiteness", {}).get("p_value")
    if p_white is not None and p_white < 0.01:
        flags.append("innovations_not_white")
    if not pos.noise.converged:
        flags.append("position_fit_not_converged")
    if {"r_along", "r_lateral"} & set(pos.noise.at_bound):
        flags.append("measurement_noise_at_bound")
    if lost_fraction > 0.1:
        flags.append("many_lost_frames")
    if pos.rejected.sum() > 0.01 * len(pos.rejected):
        flags.append("many_outliers")
    if nan_in_ok:
        flags.append("nan_coordinates_in_ok_rows")
    if not tail.available:
        flags.append("tail_beat_unavailable")
    else:
        if tail_summary.get("warning"):
            flags.append("few_fin_tips")
        if not tail_summary["agrees_with_welch"]:
            flags.append("f_tail_vs_welch")
        if tail_summary["agrees_with_commanded"] is False:
            flags.append("f_tail_vs_commanded")
        if not tail.nis_stats["consistent"]:
            flags.append("tail_nis_inconsistent")
        if tail.noise is not None and not tail.noise.converged:
            flags.append("tail_fit_not_converged")
    return flags


def _states_table(t: np.ndarray, df: pd.DataFrame, pos: PositionEstimate,
                  tail: TailBeatEstimate, ok_pos: np.ndarray) -> pd.DataFrame:  # fmt: skip
    """The states table: :data:`~pipeline.contract.STATE_COLUMNS` then
    :data:`EXTRA_COLUMNS`."""
    return pd.DataFrame(
        {
            "t": t,
            "x0": pos.pos[:, 0],
            "y0": pos.pos[:, 1],
            "vx": pos.vel[:, 0],
            "vy": pos.vel[:, 1],
            "f_tail": tail.f,
            "x0_std": pos.pos_std[:, 0],
            "y0_std": pos.pos_std[:, 1],
            "vx_std": pos.vel_std[:, 0],
            "vy_std": pos.vel_std[:, 1],
            "f_tail_std": tail.f_std,
            "ax": pos.acc[:, 0],
            "ay": pos.acc[:, 1],
            "ax_std": pos.acc_std[:, 0],
            "ay_std": pos.acc_std[:, 1],
            "theta0": df["theta0"].to_numpy(),
            "quality": df["quality"].to_numpy(),
            "lost": ~ok_pos | pos.rejected,
            "rejected": pos.rejected,
            "nis": pos.nis,
            "f_tail_flag": tail.flag,
        }
    )


def _joint_angles(tracks: pd.DataFrame, good: np.ndarray) -> np.ndarray | None:
    """(N, 3) measured phi1..phi3 of the good frames (NaN elsewhere), None when the
    tracks have none (another tracker, or the body fit off)."""
    if not all(c in tracks.columns for c in JOINT_COLUMNS):
        return None
    phi = tracks.loc[:, list(JOINT_COLUMNS)].apply(pd.to_numeric, errors="coerce")
    phi = phi.to_numpy(float, copy=True)
    if not np.isfinite(phi[good]).any():
        return None
    phi[~good] = np.nan
    return phi


def _position_summary(pos: PositionEstimate) -> dict[str, Any]:
    """The summary's ``position`` entry: model, noise, NIS and mean read-outs."""
    nis = pos.nis_stats
    speed = np.hypot(pos.vel[:, 0], pos.vel[:, 1])
    return {
        "model": pos.model,
        "noise": pos.noise.to_dict(),
        "nis": nis,
        "nis_verdict": "consistent" if nis["consistent"] else "inconsistent",
        **pos.extra,
        "vx_mean": float(np.mean(pos.vel[:, 0])),
        "vy_mean": float(np.mean(pos.vel[:, 1])),
        "speed_mean": float(np.mean(speed)),
        "vx_std_median": float(np.median(pos.vel_std[:, 0])),
        "vy_std_median": float(np.median(pos.vel_std[:, 1])),
    }


def _estimate_trial(
    tracks: pd.DataFrame,
    *,
    commanded_frequency: float | None,
    trial_id: str | None,
    source: str | None,
    options: EstimationOptions,
) -> EstimationResult:
    started = time.perf_counter()
    src = source or trial_id or "tracks"
    meas, harm, tb = options.measurements, options.harmonics, options.tail_beat
    df = validate_tracks(tracks, source=src, min_ok_frames=meas.min_ok_frames,
                         min_ok_fraction=meas.min_ok_fraction)
    n = len(df)
    t = df["t"].to_numpy()
    z = df[["x0", "y0"]].to_numpy()
    good = (df["quality"] == "ok").to_numpy()
    recovered = (df["pose_fit"].to_numpy() == 1) if "pose_fit" in df.columns else None
    guarded = _near_reflection(df["quality"].to_numpy(), t, meas.reflection_guard_s,
                               recovered)
    good = good & ~guarded
    ok_pos = good & np.isfinite(z).all(axis=1)
    lateral = lateral_displacement(df["x0"], df["y0"], df["theta0"], df["xt"], df["yt"])
    ok_lat = good & np.isfinite(lateral)

    if commanded_frequency is not None and not np.isfinite(commanded_frequency):
        commanded_frequency = None
    # a still head at the start: the CPG starts from rest (envelope ramp, rest prior)
    at_rest = starts_at_rest(t, z, ok_pos, options.priors)
    tail = estimate_tail_beat(
        t, lateral, ok_lat, commanded_frequency=commanded_frequency, method=tb.method,
        tol_hz=tb.tol_hz, use_envelope=tb.use_envelope, from_rest=at_rest,
        noise=options.noise.tail, rest_min_gap=options.priors.rest_min_gap,
    )
    # the phasors turn with the tail's smoothed frequency (its phase increments with
    # lock_to_tail_phase); a phase the fin tips do not pin has its frequency checked
    # against the head's own sway, and the tips' envelope is not used either
    diffusion = tail.phase_diffusion_per_beat
    unlocked = bool(diffusion > harm.unlocked_phase_rad)
    pos = estimate_positions(
        t, z, ok_pos, tail.f if tail.available else None,
        phase=tail.phase if tail.available and harm.lock_to_tail_phase else None,
        gain=tail.gain if tail.available and not unlocked else None, n_harm=harm.n_harm,
        n_max=harm.auto_max,
        compare_ca=harm.compare_ca, heading=df["theta0"].to_numpy(),
        noise=options.noise.position, prior=options.priors, std=options.std,
        fit_frequency_hz=tb.tol_hz if unlocked else 0.0,
    )
    pos.extra["tail_phase_diffusion_rad_per_beat"] = (diffusion if np.isfinite(diffusion)
                                                      else None)
    tol_hz = tb.tol_hz
    states = _states_table(t, df, pos, tail, ok_pos)
    phi = _joint_angles(tracks, good)
    joints = None
    if phi is not None:
        for k, c in enumerate(JOINT_COLUMNS):
            states[c] = phi[:, k]
        if tail.available:
            joints = joint_motion(t, phi, good, tail.phase)
    lost = ~ok_pos | pos.rejected
    n_lost = int(lost.sum())
    gap_len, gap_start = _longest_run(lost)
    dt_med = float(np.median(np.diff(t))) if n > 1 else float("nan")
    nan_in_ok = int((good & ~np.isfinite(z).all(axis=1)).sum())
    tail_summary = tail.summary(tol_hz)
    drive = drive_frequency(t, tail.phase, tail.ok) if tail.available else None
    if drive is not None:
        tail_summary["f_drive_hz"], tail_summary["f_drive_se_hz"] = drive
    flags = _flags(pos, tail, tail_summary, n_lost / n, nan_in_ok)
    if unlocked:
        flags.append("tail_phase_not_locked")
        f_tips = float(np.median(tail.f))
        note = (f"the fin tips do not pin the tail-beat phase ({diffusion:.2f} rad per "
                f"beat): the head's phasors take their frequency from the head's sway "
                f"({f_tips * pos.extra['sway_frequency_scale']:.3f} Hz, the tips "
                f"{f_tips:.3f} Hz) and leave the tips' envelope out")
        prior_note = tail_summary.get("warning")
        tail_summary["warning"] = f"{prior_note}; {note}" if prior_note else note

    summary: dict[str, Any] = {
        "trial_id": trial_id,
        "stage": "estimation",
        "n_frames": n,
        "n_ok": int(ok_pos.sum()),  # frames with a measurement (before gating)
        "n_lost": n_lost,
        "n_rejected": int(pos.rejected.sum()),
        "lost_fraction": n_lost / n,
        "longest_gap_frames": gap_len,
        "longest_gap_start_s": float(t[gap_start]) if gap_len else None,
        "quality_counts": {k: int(v) for k, v in df["quality"].value_counts().items()},
        "nan_coordinates_in_ok_rows": nan_in_ok,
        "duration_s": float(t[-1] - t[0]),
        "frame_interval_s": dt_med,
        "fps": 1.0 / dt_med if dt_med > 0 else None,
        "position": _position_summary(pos),
        "tail_beat": tail_summary,
        "f_tail_mean": tail_summary.get("f_mean_hz"),
        # the frequency the model is driven at (identification, validation, gap)
        "f_tail_drive": tail_summary.get("f_drive_hz"),
        "f_tail_std": tail_summary.get("f_std_hz"),
        "welch_peak_hz": tail.welch.frequency,
        "commanded_frequency_hz": commanded_frequency,
        "joints": joints,
        "flags": flags,
        "elapsed_s": time.perf_counter() - started,
    }
    return EstimationResult(states=states, summary=summary, position=pos, tail=tail)
