"""Whole-body pose of one frame: the robot's kinematic chain fitted to its coverage.

Why: the head window's centroid and a rigid head template place the head from the part
of the outline in front of a cut, and a body that bends moves that part; the error is
locked to the gait (lines at the tail-beat harmonics) and every later stage would read
it as physics.  Fitting the whole chain -- head pose and joint angles, each link with
its own outline from the robot's description -- puts the head-link CM where the
description puts it, whatever the tail does, and measures the joint angles.

The evidence is the frame's soft coverage with the censoring the head template uses
(:class:`~pipeline.vision.template.FitPixels`: glare-like, washed-out and foreign pixels
carry no information; next to glare the coverage is a bound).  The model and its
Jacobian are in :mod:`pipeline.vision._kernels_body`; this module builds each link's
signed-distance grid from its outline polygon, seeds the fit and packs the result.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.vision._kernels_body import (
    N_PARAMS,
    checker_mask,
    compact,
    coverage_at,
    fit_chain,
    fit_from,
    pixel_kinds_of,
    pixel_pass,
    pixel_pass_two,
)
from pipeline.vision.body_harmonic import HarmonicStart
from pipeline.vision.template import FitPixels

#: signed-distance grids are clipped at this many ramp widths outside/inside an edge
#: (the coarse stage's ramp, COARSE_RAMP wide, must fit inside)
_GRID_REACH = 8.0
#: the coarse stage of a fit models the edges this many times wider: its capture range
#: (where a misplaced link still feels its own pixels) grows with it
COARSE_RAMP = 4.0
#: pixels within this many ramp widths of a started outline enter its fit
_BAND = 2.5


@dataclass(frozen=True)
class BodyModel:
    """The chain the fit poses: link lengths, the head CM, each link's distance grid.

    Build it with :meth:`from_outlines`.

    Attributes
    ----------
    lengths : (4,) link lengths l0..l3, m.
    head_cm : l_c,0, nose to the head-link CM, m.
    grid : (4, ns, nt) float32 signed distance (m, > 0 inside) of each link's outline
        on a common (s, t) cell of ``cell`` m, padded with "outside".
    box : (4, 2) (s, t) of each grid's first cell.
    size : (4, 2) cells of each grid used.
    cell : grid cell, m.
    ramp : edge width of a pixel's coverage, m (the coverage goes from 0 to 1 over it).
    rigid : the build has no passive joint (phi3 held at 0).
    """

    lengths: np.ndarray
    head_cm: float
    grid: np.ndarray
    box: np.ndarray
    size: np.ndarray
    cell: float
    ramp: float
    rigid: bool = False
    joint_zone: float = 0.0

    @classmethod
    def from_outlines(cls, outlines: Sequence[np.ndarray], lengths: Sequence[float],
                      head_cm: float, *, ramp_m: float, rigid: bool = False,
                      cell_m: float | None = None, joint_zone_m: float = 0.0
                      ) -> BodyModel:  # fmt: skip
        """The model of a robot whose link ``i`` has the outline ``outlines[i]``.

        Parameters
        ----------
        outlines : four (k, 2) polygons in their link's frame: s behind the link's front
            joint (the nose for L0), t to the left, m.
        lengths, head_cm : link lengths and nose -> head-link CM, m.
        ramp_m : keyword-only, width over which a pixel's coverage rises from 0 to 1 at
            an edge (about one work pixel, widened by the optics' blur), m.
        rigid : keyword-only, hold phi3 at 0.
        cell_m : keyword-only, grid cell (default a fifth of the ramp, at most 1 mm).
        joint_zone_m : keyword-only, pixels this close (along the link) to a joint are
            left out of the fit (the outline bends round a joint smoothly; 0 = none).
        """
        if len(outlines) != 4:
            raise ValueError(f"a chain of 4 links needs 4 outlines, got {len(outlines)}")
        cell = float(cell_m or min(0.2 * ramp_m, 1e-3))
        reach = _GRID_REACH * ramp_m
        grids, boxes = [], []
        for poly in outlines:
            g, box = _distance_grid(np.asarray(poly, float), cell, reach)
            grids.append(g)
            boxes.append(box)
        ns = max(g.shape[0] for g in grids)
        nt = max(g.shape[1] for g in grids)
        # float32: the distances are float32 values (OpenCV's), so the kernels read
        # the same numbers from half the memory (their lookups are cache-bound)
        grid = np.full((4, ns, nt), -reach, np.float32)
        for i, g in enumerate(grids):
            grid[i, : g.shape[0], : g.shape[1]] = g
        return cls(lengths=np.asarray(lengths, float), head_cm=float(head_cm), grid=grid,
                   box=np.asarray(boxes, float),
                   size=np.array([g.shape for g in grids], np.int64), cell=cell,
                   ramp=float(ramp_m), rigid=bool(rigid),
                   joint_zone=float(joint_zone_m))  # fmt: skip

    def coverage(self, pose: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Model coverage of the world points (x, y) at ``pose`` (7,)."""
        return coverage_at(np.asarray(pose, float), np.asarray(x, float).ravel(),
                           np.asarray(y, float).ravel(), self.grid, self.box, self.size,
                           self.cell, self.lengths, self.head_cm, self.ramp
                           ).reshape(np.shape(x))  # fmt: skip


def _distance_grid(poly: np.ndarray, cell: float, reach: float
                   ) -> tuple[np.ndarray, tuple[float, float]]:  # fmt: skip
    """Signed distance (m, > 0 inside) of a polygon on a grid of ``cell``, clipped at
    ``reach``; and the (s, t) of its first cell."""
    s0 = float(poly[:, 0].min()) - reach - 2 * cell
    t0 = float(poly[:, 1].min()) - reach - 2 * cell
    ns = int(math.ceil((poly[:, 0].max() + reach + 2 * cell - s0) / cell)) + 1
    nt = int(math.ceil((poly[:, 1].max() + reach + 2 * cell - t0) / cell)) + 1
    # rasterise at 4x the cell with sub-pixel vertices, then distance both ways
    up = 4
    shift = 4
    pts = np.round(((poly - [s0, t0]) / cell * up - 0.5) * (1 << shift)).astype(np.int32)
    mask = np.zeros((ns * up, nt * up), np.uint8)
    # rows = s, columns = t: OpenCV points are (x=column, y=row)
    cv2.fillPoly(mask, [pts[:, ::-1].reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=shift)
    d_in = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform(1 - mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    sd = np.where(mask > 0, d_in - 0.5, -(d_out - 0.5)) * (cell / up)
    sd = cv2.resize(sd, (nt, ns), interpolation=cv2.INTER_AREA)
    return (np.clip(sd, -reach, reach).astype(np.float32),
            (s0 + 0.5 * cell, t0 + 0.5 * cell))  # fmt: skip


@dataclass
class ChainFit:
    """One frame's fitted chain.

    Attributes
    ----------
    pose : (7,) X, Y (head-link CM, m), theta0, phi1, phi2, phi3 (rad), kappa (fin
        opacity).
    std : (7,) standard deviations from the Gauss-Newton covariance scaled by the
        residual (pixels are correlated over the blur: a lower bound).
    resid : weighted RMS coverage residual of the pixels used.
    n_px : pixels used; iterations : LM iterations.
    misfit : weighted RMS residual over all the frame's pixels (:func:`misfit`).
    work : model evaluations at a pixel the fit took (a load-free measure of its cost).
    """

    pose: np.ndarray
    std: np.ndarray
    resid: float
    n_px: int
    iterations: int
    misfit: float = math.nan
    work: int = 0

    @property
    def phi(self) -> np.ndarray:
        """Joint angles phi1..phi3, rad."""
        return self.pose[3:6]


def misfit(px: FitPixels, model: BodyModel, pose: np.ndarray) -> float:
    """Weighted RMS coverage residual of ``pose`` over all of ``px``'s usable pixels
    (hinge residual for bounds): the one measure that compares fits started apart, whose
    own residuals are over the pixels near their own outline."""
    return _pixel_pass(px, model, pose, _BAND * model.ramp)[1]


def pixel_kinds(px: FitPixels) -> np.ndarray:
    """Per pixel: 0 unusable, 1 measured, 2 coverage at least ``soft``, 3 at most."""
    kind = np.where(px.valid, 1, 0).astype(np.int8)
    if px.bound is not None:
        kind = np.where(~px.valid & (px.bound > 0), 2, kind)
        kind = np.where(~px.valid & (px.bound < 0), 3, kind).astype(np.int8)
    return kind


def fit_body(px: FitPixels, model: BodyModel, start: np.ndarray, *, max_iter: int = 12,
             prior_std: Sequence[float] | None = None, max_joint_rad: float = 1.0,
             max_passive_rad: float = 1.6, fit_opacity: bool = False,
             fit_head: bool = True, ramp_scale: float = 1.0) -> ChainFit:  # fmt: skip
    """The chain fitted to a frame's pixels from ``start`` (7,).

    Parameters
    ----------
    px : the frame's pixels (world coordinates, weights, coverage, visibility).
    model : the robot's chain.
    start : X, Y, theta0, phi1, phi2, phi3, kappa to start from.
    max_iter : keyword-only, LM iterations at most.
    prior_std : keyword-only, (7,) standard deviations of a Gaussian pull towards
        ``start`` (``inf`` or None: none); it keeps a joint the pixels do not see (glare
        over the tail) where the motion predicts it, and is reported in the std.
    max_joint_rad, max_passive_rad : keyword-only, the servo joints' and the passive
        joint's range (|phi| at most this): beyond it the fin would fold into the body,
        where its pixels no longer pin it (a soft spring lets phi3 reach ~80 deg).
    fit_opacity : keyword-only, fit the fin's opacity too (else it stays at ``start``'s):
        free per frame, a fin placed wrong fades instead of moving, and the fit stalls.
    fit_head : keyword-only, fit the head pose too (else it stays at ``start``'s and only
        the joints are fitted).
    ramp_scale : keyword-only, model the edges this many times wider than
        ``model.ramp`` (a coarse stage: wider capture range, less precise).
    """
    start = np.asarray(start, float).copy()
    fixed = np.zeros(N_PARAMS, np.bool_)
    fixed[6] = not fit_opacity
    fixed[:3] = not fit_head
    if model.rigid:
        fixed[5] = True
        start[5] = 0.0
    kind = pixel_kinds(px)
    pw = np.zeros(N_PARAMS)
    if prior_std is not None:
        ps = np.asarray(prior_std, float)
        pw = np.where(np.isfinite(ps) & (ps > 0), 1.0 / np.maximum(ps, 1e-300) ** 2, 0.0)
    cov = np.zeros((N_PARAMS, N_PARAMS))
    w = px.w.astype(np.float64)
    lo, hi = _bounds(max_joint_rad, max_passive_rad)
    start[3:6] = np.clip(start[3:6], lo[3:6], hi[3:6])
    p, sse, used, it = fit_chain(start, px.x.astype(np.float64), px.y.astype(np.float64), w,
                                 px.soft.astype(np.float64), kind, model.grid, model.box,
                                 model.size, model.cell, model.lengths, model.head_cm,
                                 model.ramp * float(ramp_scale), model.joint_zone,
                                 int(max_iter), fixed, pw, lo, hi, cov)  # fmt: skip
    dof = max(used - int((~fixed).sum()), 1)
    s2 = sse / dof
    std = np.sqrt(np.maximum(np.diag(cov), 0.0) * s2)
    wsum = float(w[kind > 0].sum()) if used else 1.0
    return ChainFit(pose=p, std=std, resid=math.sqrt(sse / max(wsum, 1e-12)), n_px=int(used),
                    iterations=int(it))  # fmt: skip


def _bounds(max_joint_rad: float, max_passive_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The fit's box (lo, hi): the joints' ranges and the fin's opacity."""
    j, j3 = float(max_joint_rad), float(max_passive_rad)
    return (np.array([-np.inf, -np.inf, -np.inf, -j, -j, -j3, 0.05]),
            np.array([np.inf, np.inf, np.inf, j, j, j3, 1.5]))  # fmt: skip


def _pixel_pass(px: FitPixels, model: BodyModel, pose: np.ndarray,
                band: float) -> tuple[np.ndarray, float]:  # fmt: skip
    """:func:`~pipeline.vision._kernels_body.pixel_pass` on ``px``: the pixels within
    ``band`` of ``pose``'s outline (see :func:`select_pixels`) and ``pose``'s misfit."""
    keep = np.empty(px.x.size, np.bool_)
    mis = pixel_pass(np.asarray(pose, float), px.x, px.y, px.w, px.soft, pixel_kinds(px),
                     model.grid, model.box, model.size, model.cell, model.lengths,
                     model.head_cm, model.ramp, band, keep)  # fmt: skip
    return keep, mis


def select_pixels(px: FitPixels, model: BodyModel, start: np.ndarray, *,
                  band_m: float | None = None) -> tuple[FitPixels, float]:  # fmt: skip
    """The pixels that inform a fit from ``start`` -- the observed outline band
    (coverage strictly between 0 and 1), the started chain's outline band widened to
    reach where the fit may move it, and the pixels where the two disagree (elsewhere
    the residual is zero with a zero gradient whatever the pose nearby) -- and the
    misfit of ``start`` over all pixels (:func:`misfit`).  ``band_m``: the outline
    band's half width (default :data:`_BAND` ramp widths)."""
    band = _BAND * model.ramp if band_m is None else float(band_m)
    keep, mis = _pixel_pass(px, model, start, band)
    return px.take(keep), mis


class BodyFitter:
    """Fits the chain frame after frame, each fit warm-started from the frames before.

    Parameters
    ----------
    model : the robot's chain.
    max_iter : LM iterations per start.
    seed_angles : joint-angle starts (rad, rows of phi1, phi2, phi3) tried when no
        recent fit predicts the joints (the first frame of a segment); the best counts.
    max_gap : frames across which the previous fits predict the joints.
    reseed_factor : a predicted start whose fit leaves more than this times the recent
        frames' median residual is tried again from every seed.
    harmonic : the joints' periodic motion over the last cycles
        (:class:`~pipeline.vision.body_harmonic.HarmonicStart`; None: not used).  It
        starts the split phi2 - phi3, and a fit whose phi1 or fin direction is more
        than ``harmonic_tol_rad`` off its prediction is tried again from it (the better
        fit of the pixels is kept).
    """

    def __init__(self, model: BodyModel, *, max_iter: int = 12,
                 seed_angles: np.ndarray | None = None, max_gap: int = 2,
                 reseed_factor: float = 1.6, fit_head: bool = True,
                 checkerboard_m: float | None = None, harmonic: HarmonicStart | None = None,
                 harmonic_tol_rad: float = math.radians(8.0)) -> None:  # fmt: skip
        self.model = model
        self.harmonic = harmonic
        self.harmonic_tol = float(harmonic_tol_rad)
        self.max_iter = int(max_iter)
        if seed_angles is None:
            g = (-0.35, 0.0, 0.35)
            seed_angles = np.array([(a, b, 0.0) for a in g for b in g])
        self.seed_angles = np.asarray(seed_angles, float)
        self.seed_passive = (-0.9, -0.45, 0.0, 0.45, 0.9)
        self.max_gap = int(max_gap)
        self._hist: list[tuple[int, np.ndarray]] = []
        self._misfit: list[float] = []
        self.opacity = 1.0
        self.reseed_factor = float(reseed_factor)
        self.fit_head = bool(fit_head)
        # a chain whose tip misses the measured one by more than a third of the fin
        self.tip_tol_m = float(0.33 * model.lengths[3])
        self.checkerboard = checkerboard_m is not None
        self.cell_m = float(checkerboard_m or 0.0)
        # how far a fit's outline may lie from the predicted one (the fin's largest
        # prediction error, a third of the tail's length)
        lengths = model.lengths
        self.reach_m = float(0.33 * (lengths[1] + lengths[2] + lengths[3]) + model.ramp)

    def reset(self) -> None:
        """Forget the recent fits: the next frame is seeded afresh (after the evidence
        changed, e.g. :mod:`pipeline.vision.body_evidence` learned the fin's colour: the
        old fits' misfits are not comparable, and their basin may be wrong)."""
        self._hist = []
        self._misfit = []
        if self.harmonic is not None:
            self.harmonic.reset()

    def predicted_angles(self, slot: int) -> np.ndarray | None:
        """Joint angles (and fin opacity) predicted for ``slot`` from the last two recent
        fits (None: none recent).

        The well-seen combinations -- phi1 (L1's direction) and phi2 + phi3 (the fin's
        direction relative to L1) -- continue with most of their rate; their weakly seen
        split phi2 - phi3 (L2 is short) is held, since extrapolating its frame-to-frame
        wander would throw the start off.  A rigid build has no split: its phi2 (= phi2
        + phi3) continues like phi1.
        """
        h = [(s, p) for s, p in self._hist if 0 < slot - s <= self.max_gap + 1]
        if not h:
            return None
        s1, p1 = h[-1]
        a, b, c = p1[3], p1[4] + p1[5], p1[4] - p1[5]
        if len(h) >= 2:
            s0, p0 = h[-2]
            dt = (slot - s1) / max(s1 - s0, 1)
            a += 0.8 * dt * (p1[3] - p0[3])
            b += 0.8 * dt * ((p1[4] + p1[5]) - (p0[4] + p0[5]))
        if self.model.rigid:
            # no split to hold: phi2 is the fin's direction relative to L1
            return np.array([a, b, 0.0, p1[6]])
        h = None if self.harmonic is None else self.harmonic.predict(slot)
        if h is not None:
            c = float(h[2])  # the split of the last cycles' periodic motion
        return np.array([a, 0.5 * (b + c), 0.5 * (b - c), p1[6]])

    def _tip_off(self, f: ChainFit, tip: tuple[float, float]) -> bool:
        """The fitted chain's fin tip lies farther than ``tip_tol_m`` from the measured
        ``tip`` (False when the tip is unknown)."""
        if not all(math.isfinite(v) for v in tip):
            return False
        p, L, lc0 = f.pose, self.model.lengths, self.model.head_cm
        th = np.cumsum(np.r_[p[2], p[3:6]])
        back = -(L[0] - lc0) * np.cos(th[0]) - np.sum(L[1:] * np.cos(th[1:]))
        side = -(L[0] - lc0) * np.sin(th[0]) - np.sum(L[1:] * np.sin(th[1:]))
        return math.hypot(p[0] + back - tip[0], p[1] + side - tip[1]) > self.tip_tol_m

    def tip_seeds(self, head: tuple[float, float, float], tip: tuple[float, float]
                  ) -> list[np.ndarray]:  # fmt: skip
        """Joint-angle starts that put the fin tip near the measured ``tip``: the tail's
        bend seen from J1 shared between the joints, for several passive-joint angles
        (empty when the tip is unknown)."""
        if not all(math.isfinite(v) for v in tip):
            return []
        L = self.model.lengths
        x, y, th = head
        j1 = np.array([x, y]) - (L[0] - self.model.head_cm) * np.array([math.cos(th),
                                                                         math.sin(th)])
        d = np.asarray(tip, float) - j1
        # the tip's direction from J1, relative to straight back
        alpha = math.atan2(-d[1], -d[0]) - th
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        arm = np.array([L[1] + L[2] + L[3], L[2] + L[3], L[3]]) / (L[1] + L[2] + L[3])
        out = []
        for p3 in self.seed_passive:
            # phi1 = phi2 = b: arm . (b, b, p3) = alpha
            b = (alpha - arm[2] * p3) / (arm[0] + arm[1])
            out.append(np.array([b, b, 0.0 if self.model.rigid else p3]))
        return out

    def fit(self, px: FitPixels, slot: int, head: tuple[float, float, float],
            tip: tuple[float, float] = (math.nan, math.nan)) -> ChainFit:
        """The chain of frame ``slot`` (frames in order), seeded with the head pose
        ``head`` (X, Y of the head-link CM, theta0) from the frame's own measurement
        and, when the motion does not predict the joints, with starts through its
        measured fin tip ``tip``."""
        pred = self.predicted_angles(slot)
        # the pixels any start may use: near the observed or the predicted outline
        near = np.r_[head, pred] if pred is not None else np.r_[head, 0.0, 0.0, 0.0, 1.0]
        if not self.fit_head:
            px = self._tail_pixels(px, head)
        # (with the predicted start's coarse selection, made in the same pass)
        arr, keep0 = frame_arrays(px, self.model, near, self.reach_m,
                                  self.cell_m if self.checkerboard else 0.0,
                                  COARSE_RAMP * self.model.ramp if pred is not None else 0.0)
        # the recent good fits' misfit (a low quantile: a run of bad fits must not raise
        # the bar); until five fits exist, every seed is tried
        typical = float(np.median(self._misfit)) if len(self._misfit) >= 5 else 0.0
        best = None if pred is None else self._fit_from(arr, near, start_keep=keep0)
        if (best is None or best.misfit > self.reseed_factor * typical
                or self._tip_off(best, tip)):  # fmt: skip
            # no prediction, too few frames to judge it, a fit the pixels do not bear
            # out, or a chain whose fin tip misses the tip the frame's own pose measured
            # (a fin swung to the wrong side fits the pixels nearly as well): every
            # seed's coarse stage, the best of them refined, then the better of it and
            # the predicted start's fit; chains through the measured tip are preferred
            seeds = self.tip_seeds(head, tip) or list(self.seed_angles)
            tries = [self._fit_from(arr, np.r_[head, a, self.opacity], fine=False)
                     for a in seeds]  # fmt: skip
            agree = [f for f in tries if not self._tip_off(f, tip)] or tries
            seeded = self._fit_from(arr, min(agree, key=lambda f: f.misfit).pose)
            tries = [seeded] if best is None else [seeded, best]
            agree = [f for f in tries if not self._tip_off(f, tip)] or tries
            best = min(agree, key=lambda f: f.misfit)
        if self.harmonic is not None:
            best = self._harmonic_try(px, slot, head, best)
            self.harmonic.add(slot, best.pose)
        self._hist = [*self._hist[-2:], (int(slot), best.pose.copy())]
        self._misfit = [*self._misfit[-50:], best.misfit]
        return best

    def _harmonic_try(self, px: FitPixels, slot: int, head: tuple[float, float, float],
                      best: ChainFit) -> ChainFit:  # fmt: skip
        """``best``, or the fit started from the harmonic prediction when ``best``'s
        phi1 or fin direction is more than ``harmonic_tol`` off it and the prediction's
        fit leaves the smaller misfit (both over the pixels near the predicted chain)."""
        h = self.harmonic.predict(slot)
        if h is None:
            return best
        p = best.pose
        if max(abs(p[3] - h[0]), abs(p[4] + p[5] - h[1])) <= self.harmonic_tol:
            return best
        ang = (np.array([h[0], h[1], 0.0]) if self.model.rigid
               else np.array([h[0], 0.5 * (h[1] + h[2]), 0.5 * (h[1] - h[2])]))  # fmt: skip
        if not self.fit_head:
            px = self._tail_pixels(px, head)
        arr, _ = frame_arrays(px, self.model, np.r_[head, ang, p[6]], self.reach_m,
                              self.cell_m if self.checkerboard else 0.0)  # fmt: skip
        alt = self._fit_from(arr, np.r_[p[:3], ang, p[6]])
        here = _coarse_to_fine(arr, self.model, p, max_iter=0, fit_head=self.fit_head,
                               fine=False)  # fmt: skip
        if not alt.misfit < here.misfit:
            best.work += alt.work + here.work
            return best
        alt.work += best.work + here.work
        return alt

    def _tail_pixels(self, px: FitPixels, head: tuple[float, float, float]) -> FitPixels:
        """The pixels behind the head link's rear part (its last 4 cm on): the ones the
        joints move."""
        x, y, th = head
        L0, lc0 = self.model.lengths[0], self.model.head_cm
        behind = -((px.x - x) * math.cos(th) + (px.y - y) * math.sin(th))  # behind the CM
        return px.take(behind > (L0 - lc0) - 0.04)

    def _fit_from(self, arr: PixelArrays, start: np.ndarray, fine: bool = True,
                  start_keep: np.ndarray | None = None) -> ChainFit:  # fmt: skip
        """One start's coarse-to-fine fit (``fine`` False: its coarse stage only), with
        its misfit over all of ``arr``."""
        return _coarse_to_fine(arr, self.model, start, max_iter=self.max_iter,
                               fit_head=self.fit_head, fine=fine,
                               start_keep=start_keep)  # fmt: skip


#: a frame's pixels as the kernels take them: x, y, w, soft (float64), kind (int8)
PixelArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def pixel_arrays(px: FitPixels) -> PixelArrays:
    """``px`` as the kernels take it (kinds of :func:`pixel_kinds`)."""
    bound = np.zeros(0, np.int8) if px.bound is None else px.bound
    kind = pixel_kinds_of(px.valid, bound)
    return compact(np.ones(px.x.size, np.bool_), px.x, px.y, px.w, px.soft, kind)


def frame_arrays(px: FitPixels, model: BodyModel, near: np.ndarray, reach_m: float,
                 cell_m: float = 0.0, start_band_m: float = 0.0
                 ) -> tuple[PixelArrays, np.ndarray]:  # fmt: skip
    """The frame's pixels any start may use: those within ``reach_m`` of the outline at
    ``near`` (:func:`select_pixels`), on the black squares of a checkerboard of
    ``cell_m`` (0: all); and, of those, the ones within ``start_band_m`` of it (the
    coarse stage's selection of a fit started at ``near``, the same test made in the same
    pass; empty when 0)."""
    x, y, w, soft, kind = pixel_arrays(px) if cell_m <= 0 else compact(
        checker_mask(px.x, px.y, float(cell_m)), px.x, px.y, px.w, px.soft,
        pixel_kinds_of(px.valid, np.zeros(0, np.int8) if px.bound is None else px.bound))
    keep = np.empty(x.size, np.bool_)
    near = np.asarray(near, float)
    if start_band_m <= 0:
        pixel_pass(near, x, y, w, soft, kind, model.grid, model.box, model.size, model.cell,
                   model.lengths, model.head_cm, model.ramp, float(reach_m), keep)  # fmt: skip
        return compact(keep, x, y, w, soft, kind), _NONE
    keep2 = np.empty(x.size, np.bool_)
    pixel_pass_two(near, x, y, soft, kind, model.grid, model.box, model.size, model.cell,
                   model.lengths, model.head_cm, model.ramp, float(reach_m),
                   float(start_band_m), keep, keep2)  # fmt: skip
    return compact(keep, x, y, w, soft, kind), keep2[keep]


#: no selection given (:func:`fit_from`'s ``start_keep``)
_NONE = np.zeros(0, np.bool_)


def _coarse_to_fine(arr: PixelArrays, model: BodyModel, start: np.ndarray, *,
                    max_iter: int, fit_head: bool, fine: bool = True,
                    start_keep: np.ndarray | None = None) -> ChainFit:  # fmt: skip
    """:func:`fit_coarse_to_fine` on the kernels' arrays (one kernel call; ``fine``
    False: the coarse stage only; ``start_keep``: the coarse stage's selection at
    ``start``, when known)."""
    fixed = np.zeros(N_PARAMS, np.bool_)
    fixed[6] = True
    fixed[:3] = not fit_head
    fixed[5] = model.rigid
    lo, hi = _bounds(1.0, 1.6)
    cov = np.zeros((N_PARAMS, N_PARAMS))
    x, y, w, soft, kind = arr
    p, sse, used, it, wsum, mis, work = fit_from(
        np.asarray(start, float), x, y, w, soft, kind, model.grid, model.box, model.size,
        model.cell, model.lengths, model.head_cm, model.ramp, model.joint_zone,
        COARSE_RAMP, _BAND, int(max_iter), int(max_iter) if fine else 0, fixed, lo, hi,
        cov, True, _NONE if start_keep is None else start_keep)  # fmt: skip
    dof = max(used - int((~fixed).sum()), 1)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0) * (sse / dof))
    wsum = wsum if used else 1.0
    return ChainFit(pose=p, std=std, resid=math.sqrt(sse / max(wsum, 1e-12)), n_px=int(used),
                    iterations=int(it), misfit=float(mis), work=int(work))  # fmt: skip


def fit_coarse_to_fine(px: FitPixels, model: BodyModel, start: np.ndarray, *,
                       max_iter: int = 8, fit_head: bool = True) -> ChainFit:  # fmt: skip
    """The chain fitted from ``start`` first with edges :data:`COARSE_RAMP` times wider
    (a link a few pixels off still feels its own pixels), then with the model's edges,
    each stage on the pixels near its starting outline (:func:`select_pixels`); with its
    misfit over all of ``px`` (:func:`misfit`).

    The coarse stage holds the start's phi2 - phi3: wide edges do not see the short
    L2's bend, and left free the split wandered along its valley until the iterations
    ran out (docs/decisions/vision-body-fit.md); the fine stage fits it."""
    return _coarse_to_fine(pixel_arrays(px), model, start, max_iter=max_iter,
                           fit_head=fit_head)  # fmt: skip
