"""Step 4b: the trial's references and every frame's quality flag.

The references come from the frames the tracker measured itself (not the re-found
ones): the median blob area, the rigid head window's median shape (frames in clear
view), and the nose offset (window centroid -> nose) calibrated from the pooled
soft-mask profile.

Flags (contract): ``ok``; ``lost`` (nothing fish-like: coordinates NaN); ``wall`` (the
silhouette touches the tank edge or the frame border); ``reflection`` (the measured
pose is not trusted: the blob is much larger/smaller than the fish -- merged with a
reflection or a distractor, or partly hidden --; or the head window, a rigid part of the
robot, differs in area or lateral spread from the trial's median -- a saturated hotspot
hides the nose, a shadow joined one flank --; or glare covers the head's outline, or the
ring around the front of the head is washed out, with the window's shape also off or
much of the outline affected).  Glare over the fin only leaves the pose ``ok`` but the
fin tip NaN.  Flagged frames keep their (untrusted) coordinates for inspection.

A generic body (``body_length_m`` in the sidecar: a real fish, another robot) has no
rigid head: its head window's shape changes as the body bends (a fast-start C-bend
widens it by 30-40 %), so for it the window's shape does not flag a frame; the blob's
area, glare and the wall still do.

A tracked position outside the tank corners (the world rectangle ``[0, L] x [0, W]``
the sidecar's calibration defines) is never ``ok``: :func:`flag_outside_tank` flags it
``wall`` after every step that may move a position (recovery, whole-body fit).  ``wall``
because the contract's flags are ``ok/lost/wall/reflection`` only and ``wall`` already
means "the tank's edge makes this position untrustworthy" -- a target beyond the edge
is the extreme case (a reflection on the rim, something outside the water, or corners
that do not enclose the tank).

Why frames were flagged is counted (:data:`REASONS`, the summary's ``flag_reasons``),
and :func:`most_flagged_line` turns a trial with most frames flagged into one loud line
with the count and the likely cause.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.contract import QUALITY_LOST, QUALITY_OK, QUALITY_REFLECTION, QUALITY_WALL
from pipeline.vision.follow import window_reference
from pipeline.vision.options import VisionOptions
from pipeline.vision.pose import Measurement, nose_tip


@dataclass(frozen=True)
class TrialReferences:
    """The trial's own references (see the module docstring).

    Attributes
    ----------
    own : frames the tracker measured itself (sorted).
    ref_area : median blob area, work px.
    win_area, win_width : the head window's median area (m^2) and lateral std (m).
    tol_area, tol_width : their relative tolerances.
    nose_m : window centroid -> nose, m.
    off : window centroid -> head-link centre of mass, m (``nose_m`` - head CM).
    """

    own: list[int]
    ref_area: float
    win_area: float
    win_width: float
    tol_area: float
    tol_width: float
    nose_m: float
    off: float


def trial_references(recs: dict[int, Measurement | None], slots: np.ndarray,
                     refound: Collection[int], opts: VisionOptions, mpp: float,
                     head_cm: float, warnings: list[str],
                     nose_profile: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> TrialReferences:  # fmt: skip
    """The trial's references from the frames it measured itself; ``warnings`` gets a
    line when the nose offset cannot be calibrated (the nominal one is used).
    ``nose_profile`` is the described nose (:func:`pipeline.vision.nose_tip.tip_profile`)
    the nose's tip is fitted with (None: a free tip)."""
    fl = opts.flags
    own = [i for i in slots if i not in refound]
    areas = np.array([recs[i].area_px for i in own])
    ref_area = float(np.median(areas))
    ok_geom = [i for i in own if recs[i].glare_frac <= fl.reflection_glare_frac
               and fl.area_tolerance[0] <= recs[i].area_px / ref_area <= fl.area_tolerance[1]
               and not recs[i].touches_frame]  # fmt: skip
    pool = ok_geom if len(ok_geom) >= 3 else own
    ns = np.concatenate([recs[i].nose_s for i in pool])
    nt = np.concatenate([recs[i].nose_t for i in pool])
    na = np.concatenate([recs[i].nose_a for i in pool])
    d_nose = nose_tip(ns, nt, na, mpp, nose_profile)
    if not math.isfinite(d_nose):
        d_nose = opts.body.nose_offset_fallback_m
        warnings.append(f"nose offset could not be calibrated; a nominal "
                        f"{opts.body.nose_offset_fallback_m:g} m is used")
    # the rigid head window's shape: the trial's median over frames in clear view
    clear = [i for i in own if recs[i].glare_frac <= fl.reflection_glare_frac
             and recs[i].washed_frac <= fl.washed_frac and not recs[i].touches_frame]
    pool_w = clear if len(clear) >= 10 else own
    (win_a, win_w), (tol_a, tol_w) = window_reference(
        np.array([[recs[i].win_area_m2, recs[i].win_width_m] for i in pool_w]), fl)
    return TrialReferences(own=own, ref_area=ref_area, win_area=win_a, win_width=win_w,
                           tol_area=tol_a, tol_width=tol_w, nose_m=d_nose,
                           off=d_nose - head_cm)  # fmt: skip


#: why a frame is not ``ok`` (keys of the summary's ``flag_reasons``)
REASONS = {
    "glare": "glare or a washed-out ring over the head's outline",
    "frame_edge": "the silhouette touches the frame border",
    "tank_edge": "the silhouette within flags.wall_margin_m of the tank corners' edge",
    "outside_tank": "the tracked position outside the tank corners",
    "area": "the blob much larger or smaller than the trial's median",
    "head_shape": "the head window unlike the trial's rigid head",
    "refound": "re-found between tracked frames",
    "trajectory": "off the motion of the ok frames around it",
}


def flag_frames(recs: dict[int, Measurement | None], slots: np.ndarray, n: int,
                refs: TrialReferences, refound: Collection[int], opts: VisionOptions, *,
                rigid_head: bool = True, reasons: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Every frame's quality flag, and whether its head may be compromised (a template
    fit candidate: glare, a washed-out ring, a head window half-way off its tolerance, an
    odd blob area).  Re-found frames are ``reflection`` until their fit recovers them.

    ``rigid_head`` False (a generic body): the head window's shape flags nothing.
    ``reasons`` (optional, n strings) gets each flagged frame's reason (:data:`REASONS`).
    """
    fl = opts.flags
    why = np.full(n, "", dtype=object)
    quality = np.array([QUALITY_LOST] * n, dtype=object)
    affected = np.zeros(n, dtype=bool)
    lo_a, hi_a = fl.area_tolerance
    for i in slots:
        r = recs[i]
        ratio = r.area_px / refs.ref_area
        # a head window unlike the rigid head (NaN compares False: not flagged here)
        dev = max(abs(r.win_area_m2 / refs.win_area - 1.0) / refs.tol_area,
                  abs(r.win_width_m / refs.win_width - 1.0) / refs.tol_width)
        misshapen = rigid_head and dev > 1.0
        at_wall = r.touches_frame or r.wall_dist < fl.wall_margin_m
        # Glare on the head's outline or a washed-out ring next to it: the outline may
        # be wrong there.  Flagged when the head window also looks off (by half its
        # tolerance) or when much of the ring is affected; a little glare next to a
        # head window of the rigid head's shape leaves the pose intact.
        affected[i] = (r.glare_frac > 0.5 * fl.reflection_glare_frac
                       or r.washed_frac > 0.5 * fl.washed_frac or not dev <= 0.5
                       or not lo_a <= ratio <= hi_a)  # fmt: skip
        glare = r.glare_frac > fl.reflection_glare_frac
        washed = r.washed_frac > fl.washed_frac
        strong = max(r.glare_frac, r.washed_frac) > fl.glare_strong_frac
        if (glare or washed) and (strong or not dev <= 0.5):
            quality[i] = QUALITY_REFLECTION
            why[i] = "glare"
        elif at_wall:
            # the edge cuts the silhouette: its size and shape say nothing more
            quality[i] = QUALITY_WALL
            why[i] = "frame_edge" if r.touches_frame else "tank_edge"
        elif not lo_a <= ratio <= hi_a or misshapen:
            quality[i] = QUALITY_REFLECTION
            why[i] = "area" if not lo_a <= ratio <= hi_a else "head_shape"
        else:
            quality[i] = QUALITY_OK
    for i in refound:
        # re-found between tracked neighbours: trusted only once its head-template fit
        # is (well-determined, or in agreement with the motion around it)
        if quality[i] == QUALITY_OK:
            quality[i] = QUALITY_REFLECTION
            why[i] = "refound"
    if reasons is not None:
        reasons[:] = why
    return quality, affected


def flag_outside_tank(quality: np.ndarray, x: np.ndarray, y: np.ndarray,
                      tank_size_m: tuple[float, float], reasons: np.ndarray) -> int:  # fmt: skip
    """Flag ``wall`` (in place) every ``ok`` frame whose position (x0, y0, m) lies outside
    the tank corners' rectangle ``[0, L] x [0, W]``; returns how many were.  Every
    ``wall`` frame outside (also one the tank's edge flagged before) gets the reason
    ``outside_tank`` unless the frame border cut it."""
    L, W = tank_size_m
    with np.errstate(invalid="ignore"):
        outside = np.isfinite(x) & np.isfinite(y) & ~((x >= 0) & (x <= L) & (y >= 0)
                                                      & (y <= W))  # fmt: skip
    out = outside & (quality == QUALITY_OK)
    quality[out] = QUALITY_WALL
    reasons[outside & (quality == QUALITY_WALL) & (reasons != "frame_edge")] = "outside_tank"
    return int(out.sum())


def reason_counts(quality: np.ndarray, reasons: np.ndarray) -> dict[str, int]:
    """How many of the frames finally not ``ok`` (nor ``lost``) each reason flagged; a
    flagged frame without a recorded reason counts under its flag."""
    bad = (quality != QUALITY_OK) & (quality != QUALITY_LOST)
    keys = [r if r else str(q) for q, r in zip(quality[bad], reasons[bad], strict=True)]
    return dict(Counter(keys).most_common())


#: the likely cause of a trial with most frames flagged, by dominant reason
_CAUSES = {
    "lost": "the target was not found in most frames: the body size the tracker looks for "
            "(the robot description or body_length_m) or the contrast may not match the video",
    "glare": "glare or washed-out light over the head in most frames: shade the lights or "
             "check the exposure",
    "frame_edge": "the target runs along the frame border: the camera does not see the whole "
                  "tank",
    "tank_edge": "the target stays at the edge of the tank corners: the sidecar's "
                 "calibration.tank_corners_px may not enclose the tank",
    "outside_tank": "the track lies outside the tank corners: the sidecar's "
                    "calibration.tank_corners_px may be wrong, or the tracker follows something "
                    "outside the water",
    "area": "the blob's size varies widely: the target merges with something (a reflection, "
            "a splash, a second animal) or is partly hidden",
    "head_shape": "the head bends unlike a rigid robot head: a real animal or a flexible "
                  "robot is better tracked as a generic body (body_length_m in the sidecar)",
    "refound": "the target was lost and re-found often: it is faint or moves faster than the "
               "tracker expects",
    "trajectory": "the track jumps off the target's own motion: a second target or fast "
                  "motion",
}


def most_flagged_line(counts: Mapping[str, int], reasons: Mapping[str, int]) -> str:
    """One line when more than half the frames are not ``ok`` ("" otherwise): the count,
    the counts per flag and per reason, and the likely cause (the dominant reason's)."""
    n = sum(counts.values())
    bad = {k: v for k, v in counts.items() if k != QUALITY_OK and v}
    n_bad = sum(bad.values())
    if not n or n_bad <= 0.5 * n:
        return ""
    per = dict(reasons)
    if counts.get(QUALITY_LOST):
        per["lost"] = counts[QUALITY_LOST]
    per = {k: v for k, v in per.items() if v}
    top = max(per, key=per.get) if per else "lost"
    what = ", ".join(f"{v} {k}" for k, v in bad.items())
    why = ", ".join(f"{v} {k}" for k, v in sorted(per.items(), key=lambda kv: -kv[1]))
    return (f"{n_bad} of {n} frames ({100.0 * n_bad / n:.0f} %) flagged ({what}; reasons: "
            f"{why}); likely cause: {_CAUSES.get(top, top)}; check the track by eye "
            "(python -m pipeline.vision.overlay)")
