"""From a tracker's arrays to the tracks table, for :mod:`pipeline.vision.importers`.

The steps every importer shares: the sidecar, the time base (:func:`_fps_for`), raw
pixels to world metres through the sidecar's camera model, the heading from two world
points, integer frame numbers, and the table itself (:func:`_assemble`: lost rows for
frames without data or missing from the source, the heading unwrapped within runs).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pandas as pd

from pipeline.camera import CameraModel
from pipeline.contract import QUALITY_LOST, QUALITY_OK, TRACK_COLUMNS, Sidecar, load_sidecar
from pipeline.io import PipelineError
from pipeline.vision._import_files import Notes

_OUT_COLUMNS = [*TRACK_COLUMNS, "frame"]


def _as_sidecar(sidecar: Sidecar | str | os.PathLike) -> tuple[Sidecar, str]:
    if isinstance(sidecar, Sidecar):
        return sidecar, f"sidecar {sidecar.trial_id!r}"
    return load_sidecar(sidecar, check_stem=False), str(sidecar)


def _fps_for(
    src: str, side: Sidecar, fps: float | None, source_fps: float | None,
    source_time: np.ndarray | None,
) -> tuple[float | None, np.ndarray | None]:  # fmt: skip
    """(fps to use with frame numbers, or None) and (source time to use, or None)."""
    if fps is not None and (not math.isfinite(fps) or fps <= 0):
        raise PipelineError(f"{src}: fps {fps!r} is not a positive number; give e.g. --fps 30")
    if side.fps is not None:
        if fps is not None and not math.isclose(fps, side.fps, rel_tol=1e-9):
            raise PipelineError(
                f"{src}: --fps {fps:g} contradicts the sidecar's fps {side.fps:g}; drop --fps "
                "or fix the sidecar"
            )
        return float(side.fps), None
    if fps is not None:
        return float(fps), None
    if source_time is not None:
        st = np.asarray(source_time, float)
        if len(st) and np.isfinite(st).all() and (len(st) < 2 or (np.diff(st) > 0).all()):
            return None, st
    if source_fps is not None and math.isfinite(source_fps) and source_fps > 0:
        return float(source_fps), None
    raise PipelineError(
        f"{src}: no time base (no usable timestamps or frame rate in the file, no 'fps' in "
        "the sidecar); give --fps or add 'fps' to the sidecar"
    )


def _world(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Raw pixels (n, 2) -> world metres (n, 2); NaN rows stay NaN."""
    uv = np.asarray(uv, float)
    out = np.full(uv.shape, np.nan)
    ok = np.isfinite(uv).all(axis=1)
    if ok.any():
        out[ok] = cam.pixel_to_world(uv[ok])
    return out


def _heading(front: np.ndarray, back: np.ndarray) -> np.ndarray:
    """World heading (rad) of the axis back -> front; NaN where either point is."""
    d = front - back
    th = np.arctan2(d[:, 1], d[:, 0])
    th[~np.isfinite(d).all(axis=1) | (np.hypot(d[:, 0], d[:, 1]) == 0)] = np.nan
    return th


def _unwrap_runs(theta: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Unwrap theta within runs of consecutive frames with a finite heading."""
    out = theta.copy()
    ok = np.isfinite(theta)
    start = None
    for i in range(len(theta) + 1):
        inside = i < len(theta) and ok[i] and (start is None or frame[i] == frame[i - 1] + 1)
        if start is not None and not inside:
            out[start:i] = np.unwrap(theta[start:i])
            start = None
        if i < len(theta) and ok[i] and start is None:
            start = i
    return out


def _frames(src: str, frame: np.ndarray | None, n: int) -> np.ndarray:
    """Integer frame numbers; non-finite entries follow their predecessor (+1)."""
    if frame is None:
        return np.arange(n, dtype=np.int64)
    f = np.asarray(frame, float).ravel()
    if len(f) != n:
        raise PipelineError(
            f"{src}: 'frame' has {len(f)} values but the positions have {n}; export again"
        )
    bad = ~np.isfinite(f)
    if bad.all():
        return np.arange(n, dtype=np.int64)
    if bad.any():
        first = int(np.flatnonzero(~bad)[0])
        for i in range(n):
            if bad[i]:
                f[i] = f[first] - (first - i) if i < first else f[i - 1] + 1
    fi = np.round(f).astype(np.int64)
    if n > 1 and not (np.diff(fi) > 0).all():
        row = int(np.flatnonzero(np.diff(fi) <= 0)[0]) + 1
        raise PipelineError(
            f"{src}: frame numbers are not strictly increasing (row {row + 1}: "
            f"{fi[row - 1]} -> {fi[row]}); give one individual's file, not a merged export"
        )
    return fi


def _assemble(
    src: str, cam: CameraModel, frame: np.ndarray, *, fps: float | None,
    source_time: np.ndarray | None, point_px: np.ndarray, theta: np.ndarray | None,
    offset_m: float = 0.0, tip_px: np.ndarray | None = None,
    empty_fix: str = "check that the file holds the right individual and was exported after "
    "tracking", notes: Notes = (),
) -> pd.DataFrame:  # fmt: skip
    """Tracks table from a reference point (px), a world heading and the fin tip (px).

    ``x0 = world(point) + offset_m * (cos theta, sin theta)``; a nonzero offset needs the
    heading, so frames without one are lost then.  Frame gaps become lost rows.  ``notes``
    (the reader's, see :mod:`pipeline.vision._import_files`) go to ``df.attrs["notes"]``;
    ``empty_fix`` is the fix the "no finite position" error names.
    """
    n = len(frame)
    p = _world(cam, point_px)
    th = np.full(n, np.nan) if theta is None else np.asarray(theta, float)
    if offset_m != 0.0:
        p = p + offset_m * np.c_[np.cos(th), np.sin(th)]
    tip = _world(cam, tip_px) if tip_px is not None else np.full((n, 2), np.nan)
    have = np.isfinite(p).all(axis=1)
    if not have.any():
        raise PipelineError(
            f"{src}: no frame has a finite position (all missing, NaN or inf); {empty_fix}"
        )
    th = np.where(have, th, np.nan)
    tip = np.where(have[:, None], tip, np.nan)
    df = pd.DataFrame(
        {
            "frame": frame,
            "x0": p[:, 0],
            "y0": p[:, 1],
            "theta0": th,
            "xt": tip[:, 0],
            "yt": tip[:, 1],
            "t": (frame / fps) if fps is not None else np.asarray(source_time, float),
        }
    )
    if fps is not None and n and (frame[-1] - frame[0] + 1) > n:
        full = pd.DataFrame({"frame": np.arange(frame[0], frame[-1] + 1, dtype=np.int64)})
        df = full.merge(df, on="frame", how="left")
        df["t"] = df["frame"] / fps
    df["theta0"] = _unwrap_runs(df["theta0"].to_numpy(float), df["frame"].to_numpy())
    ok = np.isfinite(df["x0"]) & np.isfinite(df["y0"])
    df["quality"] = np.where(ok, QUALITY_OK, QUALITY_LOST)
    out = df[_OUT_COLUMNS].reset_index(drop=True)
    out.attrs["notes"] = list(notes)
    return out
