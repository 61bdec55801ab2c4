"""Step 6: assemble the tracks table, the overlays and the summary of one trial.

Head-link CM = window centroid + ``off`` along the head axis (the calibrated nose offset
minus the head link's CM behind the nose); the heading is made continuous within each
track segment; pixel positions come from the camera model.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from pipeline.contract import (
    QUALITY_LOST,
    QUALITY_OK,
    QUALITY_REFLECTION,
    QUALITY_WALL,
    TRACK_COLUMNS,
)
from pipeline.vision.flags import TrialReferences
from pipeline.vision.follow import Follower
from pipeline.vision.head_tail import segments
from pipeline.vision.pose import Measurement
from pipeline.vision.recovery import FittedPose
from pipeline.vision.result import EXTRA_COLUMNS
from pipeline.vision.scene import Scene

#: the columns of the fitted chain (pipeline.vision.body_fit)
CHAIN_COLUMNS = ("phi1", "phi2", "phi3", "phi1_std", "phi2_std", "phi3_std", "chain_x0",
                 "chain_y0", "chain_theta0", "chain_resid")
#: the columns copied from each frame's measurement (besides the pose)
_MEASURED = ("x0", "y0", "theta0", "xt", "yt", "u0", "v0", "ut", "vt", "area_px", "contrast",
             "score", "glare_frac", "front_m", "win_width_m", "win_area_m2", "washed_frac",
             *CHAIN_COLUMNS)
#: a heading change between consecutive frames above this (deg) is reported
BIG_TURN_DEG = 60
#: more lost decoded frames than this fraction is reported
LOST_WARN_FRACTION = 0.2


def measured_columns(recs: dict[int, Measurement | None], slots: np.ndarray, n: int,
                     off: float, scale: int
                     ) -> tuple[dict[str, np.ndarray], np.ndarray]:  # fmt: skip
    """The table's columns from the frames' measurements (NaN where lost), and the blob
    counts."""
    cols = {c: np.full(n, np.nan) for c in _MEASURED}
    n_blobs = np.zeros(n, dtype=int)
    for i in slots:
        r = recs[i]
        cols["x0"][i] = r.cx + off * r.ux
        cols["y0"][i] = r.cy + off * r.uy
        cols["theta0"][i] = math.atan2(r.uy, r.ux)
        cols["xt"][i], cols["yt"][i] = r.tipx, r.tipy
        cols["area_px"][i] = r.area_px * scale**2
        cols["contrast"][i] = r.contrast
        cols["score"][i] = r.skew
        cols["glare_frac"][i] = r.glare_frac
        cols["front_m"][i] = r.front_m
        cols["win_width_m"][i] = r.win_width_m
        cols["win_area_m2"][i] = r.win_area_m2
        cols["washed_frac"][i] = r.washed_frac
        if r.chain is not None:
            _chain_columns(cols, i, r)
        n_blobs[i] = r.n_blobs
    return cols, n_blobs


def _chain_columns(cols: dict[str, np.ndarray], i: int, r: Measurement) -> None:
    """The fitted chain's joint angles and head pose (SI: rad, m) and its residual."""
    ch = r.chain
    for k in range(3):
        cols[f"phi{k + 1}"][i] = ch.pose[3 + k]
        cols[f"phi{k + 1}_std"][i] = ch.std[3 + k]
    cols["chain_x0"][i], cols["chain_y0"][i], cols["chain_theta0"][i] = ch.pose[:3]
    cols["chain_resid"][i] = ch.resid


def apply_chain(cols: dict[str, np.ndarray], quality: np.ndarray) -> None:
    """The ok frames with a fitted chain take its head pose (``body_fit.cm_from_chain``)."""
    use = (quality == QUALITY_OK) & np.isfinite(cols["chain_x0"])
    for c in ("x0", "y0", "theta0"):
        cols[c][use] = cols[f"chain_{c}"][use]


def apply_fitted(cols: dict[str, np.ndarray], fitted: dict[int, FittedPose], off: float) -> None:
    """The recovered and refined frames take their fitted pose."""
    for i, p in fitted.items():
        cols["x0"][i] = p.cx + off * p.ux
        cols["y0"][i] = p.cy + off * p.uy
        cols["theta0"][i] = math.atan2(p.uy, p.ux)


def finish_heading_and_pixels(cols: dict[str, np.ndarray], slots: np.ndarray, n: int,
                              scene: Scene, warnings: list[str]) -> None:  # fmt: skip
    """Continuous heading within segments (no 2 pi jumps), pixel positions of the CM and
    the fin tip; ``warnings`` names large heading jumps (a head-tail swap would show)."""
    th = cols["theta0"]
    for seg in segments(slots, n):
        th[seg] = np.unwrap(th[seg])
    have = np.isfinite(cols["x0"])
    if have.any():
        uv = scene.cam.world_to_pixel(np.c_[cols["x0"][have], cols["y0"][have]])
        cols["u0"][have], cols["v0"][have] = uv[:, 0], uv[:, 1]
        tip = have & np.isfinite(cols["xt"])
        uvt = scene.cam.world_to_pixel(np.c_[cols["xt"][tip], cols["yt"][tip]])
        cols["ut"][tip], cols["vt"][tip] = uvt[:, 0], uvt[:, 1]
    dth = np.abs(np.diff(th))
    consecutive = np.isfinite(dth)
    big_turns = np.flatnonzero(consecutive & (dth > math.radians(BIG_TURN_DEG)))
    if big_turns.size:
        warnings.append(
            f"heading changes by more than {BIG_TURN_DEG} deg between consecutive frames at "
            f"frame(s) {', '.join(str(int(i) + 1) for i in big_turns[:5])}; check for a "
            f"head-tail swap"
        )


def tracks_table(cols: dict[str, np.ndarray], n_blobs: np.ndarray, quality: np.ndarray,
                 fit_cols: dict[str, np.ndarray], fps: float, n: int) -> pd.DataFrame:  # fmt: skip
    """The tracks table: the contract's columns, then :data:`EXTRA_COLUMNS`."""
    frame_no = np.arange(n)
    df = pd.DataFrame({
        "t": frame_no / fps, "x0": cols["x0"], "y0": cols["y0"], "theta0": cols["theta0"],
        "xt": cols["xt"], "yt": cols["yt"], "quality": quality,
    })  # fmt: skip
    df["frame"] = frame_no
    for c in ("u0", "v0", "ut", "vt", "area_px"):
        df[c] = cols[c]
    df["n_blobs"] = n_blobs
    df["contrast"] = cols["contrast"]
    df["score"] = cols["score"]
    for c in ("glare_frac", "front_m", "win_width_m", "win_area_m2", "washed_frac"):
        df[c] = cols[c]
    for c in ("pose_fit", "fit_x0", "fit_y0", "fit_resid", "fit_std_m", "fit_cover"):
        df[c] = fit_cols[c]
    for c in CHAIN_COLUMNS:
        df[c] = cols[c]
    return df[TRACK_COLUMNS + EXTRA_COLUMNS]


def overlay_outlines(recs: dict[int, Measurement | None], slots: np.ndarray,
                     cols: dict[str, np.ndarray], quality: np.ndarray, d_nose: float,
                     scene: Scene, frames: tuple[int, ...] | None
                     ) -> dict[int, dict[str, Any]]:  # fmt: skip
    """Outline, CM, nose, window centroid and fin tip in work pixels of the overlay
    frames (``frames``; None: three spread over the trial)."""
    if frames is None:
        picks = {int(slots[j]) for j in np.linspace(0, slots.size - 1, 3).round().astype(int)}
    else:
        picks = {int(v) for v in frames} & {int(v) for v in slots}
    cam, s = scene.cam, scene.scale
    overlays = {}
    for i in sorted(picks):
        r = recs[i]
        if r.contour is None:
            continue
        cm_px = cam.world_to_pixel(np.array([cols["x0"][i], cols["y0"][i]])) / s
        nose_w = np.array([r.cx + d_nose * r.ux, r.cy + d_nose * r.uy])
        nose_px = cam.world_to_pixel(nose_w) / s
        win_px = cam.world_to_pixel(np.array([r.cx, r.cy])) / s
        tip_px = (cam.world_to_pixel(np.array([r.tipx, r.tipy])) / s
                  if math.isfinite(r.tipx) else None)  # fmt: skip
        overlays[int(i)] = {
            "contour": r.contour.astype(float) * 1.0,
            "cm": cm_px, "nose": nose_px, "window_centroid": win_px, "tip": tip_px,
            "quality": str(quality[i]), "scale": s,
        }  # fmt: skip
    return overlays


def quality_counts(df: pd.DataFrame, n: int, n_decoded: int, n_recs: int,
                   warnings: list[str]) -> tuple[dict[str, int], int]:  # fmt: skip
    """Frames per flag and the undecoded frames; ``warnings`` says when the fish was
    lost in much of the decoded video."""
    counts = {q: int((df.quality == q).sum()) for q in (QUALITY_OK, QUALITY_LOST, QUALITY_WALL,
                                                        QUALITY_REFLECTION)}  # fmt: skip
    undecoded = int(n - n_recs)
    if counts[QUALITY_LOST] - undecoded > LOST_WARN_FRACTION * max(1, n_decoded):
        n_lost = counts[QUALITY_LOST] - undecoded
        warnings.append(f"fish lost in {n_lost} of {n_decoded} decoded frames")
    return counts, undecoded


def trial_summary(follower: Follower, stream: Any, refs: TrialReferences,
                  counts: dict[str, int], undecoded: int, warnings: list[str],
                  head_tail: dict[str, Any], recovery: dict[str, Any],
                  refound: set[int], outliers: dict[int, float]) -> dict[str, Any]:  # fmt: skip
    """The JSON-ready summary of one trial (timing and decoder added by the stream)."""
    sc, ln, opts = follower.scene, follower.learned, follower.opts
    n = int(stream.n_slots)
    fg = ln.app.settings
    summary: dict[str, Any] = {
        "trial_id": sc.sidecar.trial_id,
        "video": str(stream.path),
        "frames_total": n,
        "frames_decoded": int(stream.n_decoded),
        "frames_undecoded": undecoded,
        "header_frames": stream.header_frames,
        "truncated": bool(stream.truncated),
        "fps_used": float(sc.fps),
        "fps_container": stream.container_fps,
        "fps_sidecar": sc.sidecar.fps,
        "frame_size": [stream.width, stream.height],
        "work_scale": sc.scale,
        "quality_counts": counts,
        "lost": counts[QUALITY_LOST],
        "lost_fraction": counts[QUALITY_LOST] / max(1, n),
        "warnings": warnings,
        "tank_size_m": list(sc.geo.tank_size_m),
        "metres_per_pixel": sc.geo.mpp / sc.scale,
        "swim_depth_m": sc.cam.swim_depth_m,
        "nose_offset_m": refs.nose_m,
        "head_window_cut_m": opts.silhouette.head_cut_m,
        "median_area_px": refs.ref_area * sc.scale**2,
        "appearance": {
            "contrast_direction_bgr": ln.app.d.tolist(),
            "fish_colour_bgr": ln.app.fish.tolist(),
            "fish_minus_floor_bgr": ln.app.delta.tolist(),
            "contrast_snr": ln.app.snr,
            "shadow_min_ratio": fg.shadow_min,
            "glare_test": fg.glare_on,
        },
        "background": {
            "samples": int(len(ln.sample_idx)),
            "samples_with_fish": int(ln.n_sample_fish),
            "computed_fraction": ln.bg.computed_fraction,
            "uncertain_px": ln.bg.uncertain_px,
            "lowres_step": sc.step,
        },
        "head_tail": head_tail,
        "glare_recovery": recovery,
        "refound_lost": sorted(int(i) for i in refound),
        "trajectory_outliers_mm": outliers,
        "options": opts.to_dict(),
    }
    if ln.bg.uncertain_px:
        summary["warnings"].append(
            f"{ln.bg.uncertain_px} px of the background were never free of the fish in the "
            f"samples (the fish rested there most of the video); tracking there is less precise"
        )
    return summary
