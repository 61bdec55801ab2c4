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
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from pipeline.contract import QUALITY_LOST, QUALITY_OK, QUALITY_REFLECTION, QUALITY_WALL
from pipeline.vision.follow import window_reference
from pipeline.vision.options import VisionOptions
from pipeline.vision.pose import Measurement, nose_offset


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
                     head_cm: float, warnings: list[str]) -> TrialReferences:  # fmt: skip
    """The trial's references from the frames it measured itself; ``warnings`` gets a
    line when the nose offset cannot be calibrated (the nominal one is used)."""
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
    d_nose = nose_offset(ns, nt, na, mpp)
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


def flag_frames(recs: dict[int, Measurement | None], slots: np.ndarray, n: int,
                refs: TrialReferences, refound: Collection[int],
                opts: VisionOptions) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Every frame's quality flag, and whether its head may be compromised (a template
    fit candidate: glare, a washed-out ring, a head window half-way off its tolerance, an
    odd blob area).  Re-found frames are ``reflection`` until their fit recovers them."""
    fl = opts.flags
    quality = np.array([QUALITY_LOST] * n, dtype=object)
    affected = np.zeros(n, dtype=bool)
    lo_a, hi_a = fl.area_tolerance
    for i in slots:
        r = recs[i]
        ratio = r.area_px / refs.ref_area
        # a head window unlike the rigid head (NaN compares False: not flagged here)
        dev = max(abs(r.win_area_m2 / refs.win_area - 1.0) / refs.tol_area,
                  abs(r.win_width_m / refs.win_width - 1.0) / refs.tol_width)
        misshapen = dev > 1.0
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
        elif at_wall:
            # the edge cuts the silhouette: its size and shape say nothing more
            quality[i] = QUALITY_WALL
        elif not lo_a <= ratio <= hi_a or misshapen:
            quality[i] = QUALITY_REFLECTION
        else:
            quality[i] = QUALITY_OK
    for i in refound:
        # re-found between tracked neighbours: trusted only once its head-template fit
        # is (well-determined, or in agreement with the motion around it)
        if quality[i] == QUALITY_OK:
            quality[i] = QUALITY_REFLECTION
    return quality, affected
