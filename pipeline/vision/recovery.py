"""Step 5: recovery -- the trial's rigid head template fitted to compromised frames.

Candidates are the frames with kept fit pixels that are flagged ``reflection``, or
``ok`` with ``recovery.refine_ok`` and *affected* (by the trial's references: glare, a
washed-out ring or a head window half-way off its tolerance, or an odd blob area);
nothing is built or calibrated when there is none.  Each is fitted with the censored
fit (:meth:`~pipeline.vision.template.HeadTemplate.fit_censored`) from two starts -- the
motion prediction (:func:`~.gates.predict`) and the frame's own measurement -- and the
fit with the smaller residual counts.  It is *well-determined* when most of the
template's outline and of its nose is seen, its residual and pose covariance are like
those of clean frames fitted the same way (this trial's own calibration frames), and it
stays within 3 cm / 10 deg of its start.  Trusted poses are the unaffected ``ok``
frames' measurements and, after each pass over the candidates, the well-determined fits.

A well-determined fit of a ``reflection`` frame makes it ``ok`` (``pose_fit`` 1), of an
``ok`` frame replaces its pose (``pose_fit`` 2); an ``ok`` frame whose fit is not
well-determined but lands more than ``recovery.disagree_mm`` from its measurement is
flagged ``reflection``.  With ``recovery.refine_every_ok`` every other ``ok`` frame (in
clear view) takes its fit too, made while tracking (:mod:`._ok_fits`) from its own
measured pose, when it is well-determined and lands within
``recovery.refine_every_ok_mm`` of the head window's pose (``pose_fit`` 2, counted in
``refined_every_ok``), and further too (``refined_beyond_tol``) unless the frame's
whole-body chain sides with the window (``kept_by_chain``: the window's pose stays).
The accepted fits are then the trusted poses of their frames.  Last, a ``reflection``
frame whose clean fit agrees with the motion of trusted frames on both sides
(:func:`~.gates.motion_gate`) or, further from them, along its axis
(:func:`~.gates.stretch_gate`) is recovered too, first from its own
pixels and then, as a last resort, with more of them taken as bounds
(:meth:`~pipeline.vision.template.FitPixels.relax`).

The fits whose inputs are known early are computed while the tracker waits for the
decoder (:mod:`._speculative`) and taken here when their inputs are the same; the rest
run on two threads (:func:`parallel_map`).  Either way the results are those of this
module computing every fit itself, in order.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.contract import QUALITY_OK, QUALITY_REFLECTION
from pipeline.vision._ok_fits import OkFits, censored_fit
from pipeline.vision._speculative import (
    SpeculativeFits,
    calibration_start,
    candidate_start,
    own_start,
)
from pipeline.vision.follow import Follower
from pipeline.vision.gates import Pose, Trusted, motion_gate, predict, same_pose, stretch_gate
from pipeline.vision.options import RecoveryOptions, VisionOptions
from pipeline.vision.pose import Measurement
from pipeline.vision.template import FitPixels, HeadFit, HeadTemplate

#: extra columns the recovery fills (besides ``pose_fit``)
FIT_COLUMNS = ("fit_x0", "fit_y0", "fit_resid", "fit_std_m", "fit_cover")
#: calibration fits (clean frames) needed before any fit is judged
MIN_CALIBRATION = 8
#: a fit further than this from its start (m, or 10 deg) is not well-determined
MAX_SLIDE_M = 0.03
#: passes over the candidates (each adds the new well-determined fits to the trusted)
FIT_PASSES = 3
#: jobs below which the fits run serially (threads cost more than they save)
PARALLEL_MIN_JOBS = 8

#: one fit job: frame, starts (cx, cy, theta), its pixels
_Job = tuple[int, list[tuple[float, float, float]], FitPixels]


@dataclass(frozen=True)
class FittedPose:
    """The pose a frame takes from its head-template fit (window centroid, unit axis).

    ``pose_fit`` is the tracks column: 1 a flagged frame recovered, 2 an ``ok`` frame's
    pose refined.
    """

    cx: float
    cy: float
    ux: float
    uy: float
    pose_fit: int


@dataclass
class RecoveryResult:
    """What the recovery changed: the fitted poses, the ``fit_*`` and ``pose_fit``
    columns (one value per frame), and the summary's ``glare_recovery``."""

    fitted: dict[int, FittedPose]
    columns: dict[str, np.ndarray]
    summary: dict[str, Any]


@dataclass
class _Limits:
    """Acceptance limits from the trial's clean frames fitted the same way."""

    q90: list[float]  # 90th percentiles of residual, position std, heading std
    resid_max: float
    std_max: float
    rad_max: float


@dataclass
class _Fitter:
    """The recovery's fits of one trial: a kept fit when its inputs are the same."""

    template: HeadTemplate
    spec: SpeculativeFits
    reuse: bool
    censored: Callable[[HeadTemplate, FitPixels, tuple], HeadFit]
    recs: dict[int, Measurement | None]
    mpp: float
    pmap: Callable = field(default=map)
    #: the template is the one the ok frames were fitted with while tracking
    ok_template: bool = False

    def fit(self, px: FitPixels, start: tuple[float, float, float, float]) -> HeadFit:
        f = self.spec.get(px, start) if self.reuse else None
        return self.censored(self.template, px, start) if f is None else f

    def fit_clean(self, item: tuple[Measurement, FitPixels]) -> HeadFit:
        m, px = item
        return self.fit(px, calibration_start(m))

    def fit_candidate(self, job: _Job) -> tuple[HeadFit, tuple[float, float, float]] | None:
        """The best of the fits of the frame's pixels from its starts (the smallest
        residual), with the start it came from."""
        i, starts, px = job
        r = self.recs[i]
        th_m = math.atan2(r.uy, r.ux)
        best: tuple[HeadFit, tuple[float, float, float]] | None = None
        for st in starts:
            # heading sign: the measured one (continuity carried it)
            th = st[2] + (math.pi if math.cos(st[2] - th_m) < 0 else 0.0)
            if best is not None and same_pose(
                    (st[0], st[1], th),
                    (best[0].cx, best[0].cy, math.atan2(best[0].uy, best[0].ux)), self.mpp):
                continue  # it starts where the last fit converged
            f = self.fit(px, candidate_start(st, r))
            if f.success and (best is None or f.resid < best[0].resid):
                best = (f, (st[0], st[1], th))
        return best

    def run(self, jobs: list[_Job]) -> list[tuple[HeadFit, tuple[float, float, float]] | None]:
        return self.pmap(self.fit_candidate, jobs)


def parallel_map(n_jobs: int) -> Callable:
    """``map`` over two threads (results in order) for ``n_jobs`` >= 8, else serial.

    For the template fits after tracking: their numba kernels release the GIL, and by
    then the reader thread has finished, so its core is free.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    if n_jobs < PARALLEL_MIN_JOBS or cores < 2:
        return lambda fn, items: [fn(x) for x in items]

    def pmap(fn, items):
        items = list(items)
        if len(items) < PARALLEL_MIN_JOBS:
            return [fn(x) for x in items]
        with ThreadPoolExecutor(max_workers=2) as ex:
            return list(ex.map(fn, items))

    return pmap


def recover_glare(follower: Follower, recs: dict[int, Measurement | None], slots: np.ndarray,
                  quality: np.ndarray, off: float, max_gap: int, affected: np.ndarray
                  ) -> RecoveryResult:  # fmt: skip
    """Template fits of the frames whose head may be compromised (module docstring).

    ``off`` is the window centroid -> head-link CM distance (m) for the ``fit_x0``,
    ``fit_y0`` columns; ``quality`` is updated in place.
    """
    opts = follower.opts
    n = len(quality)
    cols: dict[str, np.ndarray] = {c: np.full(n, np.nan) for c in FIT_COLUMNS}
    cols["pose_fit"] = np.zeros(n, dtype=int)
    result = RecoveryResult(fitted={}, columns=cols, summary={})
    pending, cand = _candidates(follower, recs, slots, quality, affected)
    summ = result.summary
    summ.update({"template_frames": 0, "candidates": len(cand), "recovered": 0,
                 "refined": 0, "calibrated": False, "motion_gated": []})  # fmt: skip
    st = follower.state
    template_frames, calib_frames = st.template_frames, st.calib
    st.template_frames, st.calib = [], []
    every = follower.ok_fits if opts.recovery.refine_every_ok else None
    if not cand and (every is None or not (every.fits or every.waiting())):
        # a clean trial pays nothing for the recovery (unless its ok frames are refined)
        return result
    fitter, calib = _fitter(follower, recs, quality, template_frames, calib_frames)
    summ.update(template_frames=fitter.template.n_frames, calibrated=True)
    if not fitter.template.ready or len(calib) < MIN_CALIBRATION:
        return result
    # The fits are independent within a step (calibration; each pass over the
    # candidates): they run on two threads (the fit's kernels release the GIL; the
    # reader has finished, its core is free), in order, so the results are the same.
    fitter.pmap = parallel_map(len(calib) + len(cand))
    fitter.template.build()  # not lazily inside the threads
    limits = _calibrate(fitter, calib, opts.recovery, summ)
    if limits is None:
        return result
    pixels = {i: pending[i]() for i in cand}
    trusted: Trusted = {int(i): Pose.of(recs[i]) for i in slots
                        if quality[i] == QUALITY_OK and not affected[i]}
    if every is not None:
        _refine_every_ok(fitter, every, pending, set(cand), slots, quality, affected,
                         limits, opts.recovery, off, trusted, result)  # fmt: skip
    done, last = _fit_passes(fitter, cand, pixels, trusted, limits, opts, max_gap, off, cols)
    summ["contradicted"] = _contradicted(recs, quality, done, last, opts.recovery)
    span = max(2, int(round(opts.recovery.motion.span_s * follower.scene.fps)))
    gate = _Gate(trusted, limits, opts.recovery, span, follower.scene.fps)
    moved, stretched = gate({i: f for i, f in last.items()
                             if i not in done and quality[i] == QUALITY_REFLECTION})
    done.update(moved)
    done.update(stretched)
    summ["motion_gated"] = sorted(int(i) for i in moved)
    summ["stretch_gated"] = sorted(int(i) for i in stretched)
    _last_resort(fitter, gate, cand, pixels, done, quality, max_gap, summ)
    summ.update(fits_while_tracking=fitter.spec.computed, fits_reused=fitter.spec.reused)
    _apply(done, quality, result)
    return result


def _candidates(follower: Follower, recs: dict[int, Measurement | None], slots: np.ndarray,
                quality: np.ndarray, affected: np.ndarray
                ) -> tuple[dict[int, Callable[[], FitPixels]], list[int]]:  # fmt: skip
    """The frames' kept fit pixels (taken from their measurements) and the candidates."""
    kept = [int(i) for i in slots if recs[i] is not None and recs[i].fit_px is not None]
    pending = {i: recs[i].fit_px for i in kept}
    for i in kept:
        recs[i].fit_px = None
    # a frame kept to teach or calibrate the template may be flagged (or affected) by
    # the trial's references, which differ from the running ones: its pixels are here
    st = follower.state
    for slot, m, px in st.template_frames + st.calib:
        if recs.get(slot) is m:
            pending.setdefault(int(slot), px)
    refine = follower.opts.recovery.refine_ok
    cand = sorted(i for i in pending if quality[i] == QUALITY_REFLECTION
                  or (refine and quality[i] == QUALITY_OK and affected[i]))
    return pending, cand


def _fitter(follower: Follower, recs: dict[int, Measurement | None], quality: np.ndarray,
            template_frames: list, calib_frames: list
            ) -> tuple[_Fitter, list[tuple[Measurement, FitPixels]]]:  # fmt: skip
    """The trial's template (the one built while tracking when it is from exactly these
    frames) and the calibration frames that still stand."""
    use = [(slot, m, px) for slot, m, px in template_frames
           if recs.get(slot) is m and quality[slot] == QUALITY_OK]
    spec = follower.spec
    # the fits made while tracking count when the template is the one built here: from
    # exactly these frames (the trial's flags may have dropped one)
    frames = [(slot, m) for slot, m, _ in use]
    reuse = spec.matches(frames)
    ok_template = follower.ok_fits.matches(frames)
    if reuse:
        template = spec.template
    elif ok_template:
        template = follower.ok_fits.template  # the same build from the same frames
    else:
        template = HeadTemplate(follower.scene.geo.mpp)
        for _slot, m, px in use:
            template.add(px(), m.cx, m.cy, m.ux, m.uy)
    calib = [(m, px()) for slot, m, px in calib_frames
             if recs.get(slot) is m and quality[slot] == QUALITY_OK]
    fitter = _Fitter(template=template, spec=spec, reuse=reuse,
                     censored=censored_fit(follower.opts.recovery), recs=recs,
                     mpp=follower.scene.geo.mpp, ok_template=ok_template)  # fmt: skip
    return fitter, calib


def _calibrate(fitter: _Fitter, calib: list[tuple[Measurement, FitPixels]],
               rec: RecoveryOptions, summ: dict) -> _Limits | None:  # fmt: skip
    """Acceptance limits from clean frames started 4 mm / 1 deg off their measured pose;
    None (no recovery) with too few, or when their fits land off their poses."""
    cal = []
    for (m, _), f in zip(calib, fitter.pmap(fitter.fit_clean, calib), strict=True):
        if f.success:
            cal.append((f.resid, f.std_m, f.std_rad, math.hypot(f.cx - m.cx, f.cy - m.cy)))
    summ["calibration_frames"] = len(cal)
    if len(cal) < MIN_CALIBRATION:
        return None
    ca = np.array(cal)
    q90 = [float(v) for v in np.quantile(ca[:, :3], 0.9, axis=0)]
    lim = _Limits(q90=q90, resid_max=rec.fit.resid_factor * q90[0],
                  std_max=rec.fit.std_factor * q90[1], rad_max=rec.fit.std_factor * q90[2])
    agree = float(np.median(ca[:, 3]))
    summ.update(resid_max=lim.resid_max, std_max_m=lim.std_max, std_max_rad=lim.rad_max,
                clean_fit_vs_measured_m=agree)
    if agree > rec.agree_mm * 1e-3:
        # the template does not reproduce the clean frames' poses (learned from frames
        # that were not the robot's head, or too few): no recovery in this trial
        summ["disabled"] = f"clean frames' fits are {agree * 1e3:.1f} mm off their poses"
        return None
    return lim


def _well_determined(f: HeadFit, st: tuple[float, float, float], lim: _Limits,
                     rec: RecoveryOptions) -> bool:  # fmt: skip
    """Whether a fit is well-determined on its own (see the module docstring)."""
    fo = rec.fit
    near = (math.hypot(f.cx - st[0], f.cy - st[1]) < MAX_SLIDE_M
            and math.cos(math.atan2(f.uy, f.ux) - st[2]) > math.cos(math.radians(10)))
    well = (f.cover >= fo.cover_min and f.cover_nose >= fo.nose_cover_min
            and f.resid <= lim.resid_max and f.std_m <= lim.std_max
            and f.std_rad <= lim.rad_max and near)  # fmt: skip
    if not well and fo.low_cover_min <= f.cover < fo.cover_min:
        k, ks = fo.low_cover_factor, fo.low_cover_std_factor
        q90 = lim.q90
        well = (f.cover_nose >= fo.nose_cover_min and near
                and f.resid <= k * q90[0] and f.std_m <= ks * q90[1]
                and f.std_rad <= ks * q90[2])  # fmt: skip
    return well


def _refine_every_ok(fitter: _Fitter, every: OkFits, pending: dict[int, Callable[[], FitPixels]],
                     cand: set[int], slots: np.ndarray, quality: np.ndarray,
                     affected: np.ndarray, lim: _Limits, rec: RecoveryOptions, off: float,
                     trusted: Trusted, result: RecoveryResult) -> None:  # fmt: skip
    """``recovery.refine_every_ok``: the ok frames in clear view (not candidates) take
    their template fit -- made while tracking, or now from their kept pixels -- when it
    is well-determined from their own pose and, when it lands further than
    ``refine_every_ok_mm`` from it, the frame's fitted chain does not side with the
    window (:func:`chain_referee`); the accepted fits become their trusted poses.
    Nothing when the template the fits were made with is not the trial's (its flags
    dropped one of its frames)."""
    summ, cols, recs = result.summary, result.columns, fitter.recs
    summ.update(refined_every_ok=0, every_ok_fitted=0, every_ok_dropped=every.dropped,
                refined_beyond_tol=0, kept_by_chain=0)
    if every.template is not None and not fitter.ok_template:
        summ["every_ok_skipped"] = "the trial's flags dropped a frame of the template"
        return
    fits: dict[int, HeadFit] = {}
    todo: list[tuple[int, Callable[[], FitPixels]]] = []
    waiting = every.waiting()  # (a template was never built while tracking)
    for i in (int(k) for k in slots):
        r = recs[i]
        if quality[i] != QUALITY_OK or affected[i] or i in cand:
            continue
        early = every.fits.get(i)
        if early is not None:
            if early[0] is r:  # (not when the frame was measured again since)
                fits[i] = early[1]
            continue
        w = waiting.get(i)
        px = w[1] if w is not None and w[0] is r else pending.get(i)
        if px is not None:
            todo.append((i, px))
    done = fitter.pmap(lambda job: fitter.fit(job[1](), own_start(recs[job[0]])), todo)
    fits.update({i: f for (i, _), f in zip(todo, done, strict=True)})
    summ["every_ok_fitted"] = len(fits)
    tol = rec.refine_every_ok_mm * 1e-3
    for i in sorted(fits):
        f, r = fits[i], recs[i]
        if not f.success:
            continue
        cols["fit_x0"][i] = f.cx + off * f.ux
        cols["fit_y0"][i] = f.cy + off * f.uy
        cols["fit_resid"][i], cols["fit_std_m"][i], cols["fit_cover"][i] = (
            f.resid, f.std_m, f.cover)
        own = (r.cx, r.cy, math.atan2(r.uy, r.ux))
        if not _well_determined(f, own, lim, rec):
            continue
        if math.hypot(f.cx - r.cx, f.cy - r.cy) > tol:
            if chain_referee(f, r, off, tol) == "window":
                summ["kept_by_chain"] += 1
                continue
            summ["refined_beyond_tol"] += 1
        cols["pose_fit"][i] = 2
        result.fitted[i] = FittedPose(f.cx, f.cy, f.ux, f.uy, 2)
        trusted[i] = Pose.of(f)
        summ["refined_every_ok"] += 1


def chain_referee(f: HeadFit, r: Measurement, off: float, tol: float) -> str:
    """Which of a frame's two head poses that disagree its fitted chain confirms:
    ``"fit"`` (the template fit ``f``), ``"window"`` (the head window's ``r``) or ``""``
    (no chain, or it lies within ``tol`` (m) of neither, or is no nearer one).

    Why: the head window is placed by the outline's own pixels, and a dark floor line
    along the flank or just ahead of the nose moves it by 3-5 mm on a dark robot; the
    rigid template's censored fit moves less, and the whole-body chain, pinned by the
    rest of the body, least (``docs/decisions/vision-fit-beyond-tol.md``).  A fit that
    slid off while passing its own tests is what the chain is asked about.  The
    head-link CMs are compared (``off``: window centroid -> CM, m, along the axis).
    """
    ch = r.chain
    if ch is None or not (math.isfinite(ch.pose[0]) and math.isfinite(ch.pose[1])):
        return ""
    to_fit = math.hypot(ch.pose[0] - (f.cx + off * f.ux), ch.pose[1] - (f.cy + off * f.uy))
    to_win = math.hypot(ch.pose[0] - (r.cx + off * r.ux), ch.pose[1] - (r.cy + off * r.uy))
    if to_fit <= tol and to_fit < to_win:
        return "fit"
    if to_win <= tol and to_win < to_fit:
        return "window"
    return ""


def front_reference(recs: dict[int, Measurement | None], trusted: Trusted) -> float:
    """The trusted frames' median ``front_m`` (head-window centroid -> front of the soft
    mask, m); NaN without any."""
    v = [recs[i].front_m for i in trusted if recs.get(i) is not None]  # type: ignore[union-attr]
    v = [x for x in v if math.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def fit_starts(r: Measurement, pred: Pose | None, front_ref: float) -> list[Pose]:
    """A candidate's fit starts: the motion prediction (when there is one), its own
    measured pose and, when the blob's front lies further than a fit may slide
    (``MAX_SLIDE_M``) from where the trial's head puts it (``front_ref``), that pose
    moved along its axis until its front is there.

    Why the last: a hotspot that cuts the robot in two leaves the head as a short piece,
    and the head window, placed from the piece's own centroid, lies centimetres ahead of
    the head (``refind.relook_flagged``); the piece's front, the nose in plain view, is
    where it is.  From its own pose a well-determined fit could not be accepted (it would
    slide too far).
    """
    own = Pose.of(r)
    starts = [own] if pred is None else [pred, own]
    shift = r.front_m - front_ref
    if math.isfinite(shift) and abs(shift) > MAX_SLIDE_M:
        starts.append(Pose(own.cx + shift * r.ux, own.cy + shift * r.uy, own.theta))
    return starts


def _fit_passes(fitter: _Fitter, cand: list[int], pixels: dict[int, FitPixels],
                trusted: Trusted, lim: _Limits, opts: VisionOptions, max_gap: int,
                off: float, cols: dict[str, np.ndarray]
                ) -> tuple[dict[int, HeadFit], dict[int, HeadFit]]:  # fmt: skip
    """Passes over the candidates: the well-determined fits (added to ``trusted`` after
    each pass) and every candidate's last fit; a candidate is refitted only when new
    trusted neighbours moved its prediction.  The first fit of each starts from
    :func:`fit_starts`."""
    recs, mpp = fitter.recs, fitter.mpp
    front_ref = front_reference(recs, trusted)
    done: dict[int, HeadFit] = {}
    last: dict[int, HeadFit] = {}
    tried: dict[int, Pose | None] = {}
    for _pass in range(FIT_PASSES):
        keys = np.array(sorted(trusted), dtype=int)
        new: dict[int, HeadFit] = {}
        jobs: list[_Job] = []
        for i in cand:
            if i in done:
                continue
            pred = predict(trusted, keys, i, max_gap)
            if i in tried:
                old = tried[i]
                if pred is None or (old is not None and same_pose(pred, old, mpp)):
                    continue
                starts = [pred]
            else:
                starts = fit_starts(recs[i], pred, front_ref)
            tried[i] = pred
            jobs.append((i, starts, pixels[i]))
        for (i, _, _), best in zip(jobs, fitter.run(jobs), strict=True):
            if best is None:
                continue
            f, st = best
            last[i] = f
            cols["fit_x0"][i] = f.cx + off * f.ux
            cols["fit_y0"][i] = f.cy + off * f.uy
            cols["fit_resid"][i], cols["fit_std_m"][i], cols["fit_cover"][i] = (
                f.resid, f.std_m, f.cover)
            if _well_determined(f, st, lim, opts.recovery):
                new[i] = f
        if not new:
            break
        done.update(new)
        for i, f in new.items():
            trusted[i] = Pose.of(f)
    return done, last


def _contradicted(recs: dict[int, Measurement | None], quality: np.ndarray,
                  done: dict[int, HeadFit], last: dict[int, HeadFit],
                  rec: RecoveryOptions) -> int:  # fmt: skip
    """Flag the ok frames touched by glare whose fit, though not well-determined, lands
    far from the measured pose (the measurement is contradicted); how many."""
    n = 0
    for i, f in last.items():
        r = recs[i]
        if (i not in done and quality[i] == QUALITY_OK
                and math.hypot(f.cx - r.cx, f.cy - r.cy) > rec.disagree_mm * 1e-3):
            quality[i] = QUALITY_REFLECTION
            n += 1
    return n


class _Gate:
    """The two gates for fits that are clean but not well-determined on their own."""

    def __init__(self, trusted: Trusted, lim: _Limits, rec: RecoveryOptions, span: int,
                 fps: float) -> None:  # fmt: skip
        self.trusted, self.lim, self.rec, self.span, self.fps = trusted, lim, rec, span, fps

    def __call__(self, fits: dict[int, HeadFit]
                 ) -> tuple[dict[int, HeadFit], dict[int, HeadFit]]:  # fmt: skip
        """The clean ``fits`` the motion gate accepts, and of the others those the
        stretch gate accepts: longer stretches (the nose under glare for up to half a
        second), the along-axis position alone against the motion of trusted frames."""
        lim, mo, sg = self.lim, self.rec.motion, self.rec.stretch
        k = mo.fit_factor
        clean = {i: f for i, f in fits.items() if f.resid <= k * lim.resid_max
                 and f.std_m <= k * lim.std_max and f.std_rad <= k * lim.rad_max}
        moved = motion_gate(self.trusted, {i: f for i, f in clean.items()
                                           if f.cover >= mo.cover_min}, self.span,
                            mo.along_mm * 1e-3, mo.lat_mm * 1e-3, math.radians(mo.deg),
                            tol_reference=mo.reference_mm * 1e-3)  # fmt: skip
        stretched = stretch_gate(self.trusted, {i: f for i, f in clean.items() if i not in moved
                                                and f.cover >= sg.cover_min},
                                 min_gap=self.span, max_gap=int(sg.max_s * self.fps),
                                 tol=sg.along_mm * 1e-3)  # fmt: skip
        return moved, stretched


def _last_resort(fitter: _Fitter, gate: _Gate, cand: Sequence[int],
                 pixels: dict[int, FitPixels], done: dict[int, HeadFit], quality: np.ndarray,
                 max_gap: int, summ: dict) -> None:  # fmt: skip
    """The frames still flagged, refitted with the fish-like pixels off the blob as
    bounds, then also the pixels next to them, then also those next to washed-out
    pixels (the less relaxed first: the more bounds, the less the fit is determined),
    accepted by the same two gates on the same terms only."""
    trusted, recs = gate.trusted, fitter.recs
    keys = np.array(sorted(trusted), dtype=int)
    summ.update(relaxed_fits=0, relaxed_gated=[])
    for level in (1, 2, 3):
        jobs: list[_Job] = []
        for i in cand:
            px = (pixels[i].relax(level)
                  if i not in done and quality[i] == QUALITY_REFLECTION else None)  # fmt: skip
            if px is not None:
                pred = predict(trusted, keys, i, max_gap)
                own = Pose.of(recs[i])
                jobs.append((i, [own] if pred is None else [pred, own], px))
        summ["relaxed_fits"] += len(jobs)
        moved, stretched = gate({i: best[0] for (i, _, _), best
                                 in zip(jobs, fitter.run(jobs), strict=True)
                                 if best is not None})  # fmt: skip
        gated = moved | stretched
        done.update(gated)
        summ["relaxed_gated"] = sorted(summ["relaxed_gated"] + [int(i) for i in gated])


def _apply(done: dict[int, HeadFit], quality: np.ndarray, result: RecoveryResult) -> None:
    """The accepted fits become the frames' poses: flagged frames ``ok`` (pose_fit 1),
    ok frames refined (pose_fit 2)."""
    summ, cols = result.summary, result.columns
    for i, f in done.items():
        if quality[i] == QUALITY_REFLECTION:
            quality[i] = QUALITY_OK
            cols["pose_fit"][i] = 1
            summ["recovered"] += 1
        else:
            cols["pose_fit"][i] = 2
            summ["refined"] += 1
        result.fitted[i] = FittedPose(f.cx, f.cy, f.ux, f.uy, int(cols["pose_fit"][i]))
