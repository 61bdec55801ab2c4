"""The whole-body fit's evidence of a fin whose colour is not the body's.

Why: the soft coverage every fit reads is the fraction of a pixel covered by the fish
along the *body's* learned contrast direction (:mod:`pipeline.vision.pose`).  A robot
whose fin is another colour than its body -- a black plate on an orange robot over blue
tiles -- has a fin of coverage ~0 there: the fin's pixels read as floor, the fin is not
part of the blob, so the region of interest cuts it and the floor ring added round the
ROI says "floor" where it is.  The chain fit then puts the fin where nothing
contradicts it (into glare-like pixels, folded back), and the joint angles of those
trials were off by 10-30 deg RMS (docs/decisions/vision-body-fit-fin-colour.md).

This module learns the trial's fin colour from the first fitted frames -- the pixels
that are not body, are valid, and are darker than any shadow (brightness ratio to the
floor below the foreground's ``shadow_min``) -- and, when such a colour exists and is not
one a shadow makes (a floor darkened by one common factor), adds its coverage to the
body fit's pixels: the projection of (pixel - floor) on (fin - floor), 0..1.  Pixels that
a shadow could have made as well (darkened within the shadows' range, slightly fin-like,
not body) carry no information.  The ROI's pixels and the floor ring both get the fin's
coverage, so a fin outside the ROI is seen.  A trial whose fin has the body's colour
(or is darker along the body's direction, as on a light floor) finds no such pixels and
keeps the body coverage alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.vision._kernels_body import fin_pixels, gather_colours, ring_places
from pipeline.vision.body_fit import BodyFitter, BodyModel, ChainFit
from pipeline.vision.pose import Measurement, floor_ring
from pipeline.vision.template import FitPixels

#: pixels with less body coverage than this may be fin (or floor)
_NOT_BODY = 0.2
#: a pixel darkened to at least this share of its floor is floor-like (caustics,
#: shadows); below it, and above ``shadow_min``, a shadow and a fin look alike
_FLOOR_LIKE = 0.9
#: fin coverage below this in an ambiguous pixel is floor noise, not a possible fin
_AMBIGUOUS_MIN = 0.1


@dataclass
class BodyPixels:
    """The body fit's pixels of one frame with their colours.

    Attributes
    ----------
    px : the pixels (the ROI's first, then the floor ring round the ROI).
    n_roi : how many of them are the ROI's (the rest: the floor ring, body coverage 0).
    colour : (n, 3) float32 BGR of each pixel in the frame.
    floor : (n, 3) float32 BGR of the background model there.
    known : (n,) bool, None: all; where the floor is known (the background tile was
        computed; elsewhere the pixel keeps its body coverage).
    rows, cols : (n,) the pixels' places in the frame (None: unknown).
    """

    px: FitPixels
    n_roi: int
    colour: np.ndarray
    floor: np.ndarray
    known: np.ndarray | None = None
    rows: np.ndarray | None = None
    cols: np.ndarray | None = None

    def fill_floor(self, bg) -> None:
        """Read the floor of the pixels not known yet from ``bg`` (computing its tiles)."""
        if self.known is None or self.known.all() or self.rows is None:
            return
        unk = ~self.known
        r, c = self.rows[unk], self.cols[unk]
        bg.ensure(int(c.min()), int(r.min()), int(c.max()) + 1, int(r.max()) + 1)
        self.floor[unk] = np.asarray(bg.med)[r, c]
        self.known = None


def body_pixels(m: Measurement, frame: np.ndarray, bg, X: np.ndarray, Y: np.ndarray,
                area: np.ndarray, *, radius_m: float, back_m: float, pad_px: int,
                compute_floor: bool = False) -> BodyPixels | None:  # fmt: skip
    """The body fit's pixels of the frame of ``m`` (the disk of ``radius_m`` centred
    ``back_m`` behind the head window's centroid, with the floor ring ``pad_px`` wide
    round the ROI: :func:`pipeline.vision.pose.floor_ring`) and their colours in
    ``frame`` (work resolution) and in the background model ``bg``.  None when the
    measurement does not say where its ROI lies.

    ``compute_floor`` False: only the background tiles already computed are read, since
    computing one now changes the tracking (a tile's statistics depend on the sample
    bank at the time it is made); a pixel without one keeps the floor ring's reading
    (its colour is its floor's).  True (a trial whose fin colour is known): the missing
    tiles are computed."""
    if m.fit_src is None or m.roi is None:
        return None
    px0 = m.fit_src(1, radius_m=radius_m, back_m=back_m, pad_px=0)()
    if px0.rows is None or px0.cols is None:
        return None
    x0, y0, x1, y1 = m.roi
    centre = (m.cx - back_m * m.ux, m.cy - back_m * m.uy)
    px = floor_ring(px0, X, Y, area, m.roi, pad_px, centre, radius_m)
    H, W = X.shape
    a0, b0 = max(0, x0 - pad_px), max(0, y0 - pad_px)
    a1, b1 = min(W, x1 + pad_px), min(H, y1 + pad_px)
    n = px.x.size
    rr = np.empty(n, np.int32)
    cc = np.empty(n, np.int32)
    n0 = px0.x.size
    rr[:n0] = y0 + px0.rows
    cc[:n0] = x0 + px0.cols
    if n > n0:  # the ring's pixels, in floor_ring's (row-major) order
        f32 = np.float32
        k = ring_places(X, Y, a0, b0, a1, b1, x0, y0, x1, y1, f32(centre[0]), f32(centre[1]),
                        f32(radius_m**2), rr[n0:], cc[n0:])  # fmt: skip
        if k != n - n0:
            return None
    if compute_floor:
        bg.ensure(a0, b0, a1, b1)
    done = np.zeros((0, 0), np.bool_) if compute_floor else bg.computed_tiles
    colour = np.empty((n, 3), np.float32)
    floor = np.empty((n, 3), np.float32)
    known = np.empty(n, np.bool_)
    gather_colours(np.ascontiguousarray(frame[b0:b1, a0:a1]), a0, b0, bg.med, done,
                   int(bg.tile), rr, cc, colour, floor, known)  # fmt: skip
    return BodyPixels(px=px, n_roi=int(n0), colour=colour, floor=floor,
                      known=None if done.size == 0 else known, rows=rr, cols=cc)


def darkness(colour: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Per pixel, the factor ``k`` that best makes ``colour`` of ``k floor`` (least
    squares): a shadow darkens a floor by one common factor."""
    c, f = np.asarray(colour, float), np.asarray(floor, float)
    return np.sum(c * f, axis=1) / np.maximum(np.sum(f * f, axis=1), 1e-6)


def fin_coverage(colour: np.ndarray, floor: np.ndarray, fin: np.ndarray) -> np.ndarray:
    """Per pixel, the fraction covered by a fin of colour ``fin`` (BGR) over ``floor``:
    the projection of (colour - floor) on (fin - floor), clipped to 0..1."""
    d = np.asarray(fin, float)[None, :] - np.asarray(floor, float)
    a = np.sum((np.asarray(colour, float) - floor) * d, axis=1)
    return np.clip(a / np.maximum(np.sum(d * d, axis=1), 1e-6), 0.0, 1.0)


@dataclass
class _Pending:
    """A learning frame's fit, made before the fin's colour was known."""

    bp: BodyPixels
    slot: int
    head: tuple[float, float, float]
    tip: tuple[float, float]
    fit: ChainFit


@dataclass
class FinColour:
    """Learns a trial's fin colour from its first frames, then adds the fin's coverage.

    Parameters
    ----------
    fin_area_px : the fin's area in work pixels (from the robot's description).
    shadow_min : the foreground's lowest brightness ratio a shadow reaches.
    learn_frames : frames the colour is learned from.  They are fitted on the body
        coverage first, and fitted again once a fin colour is found (the warm start
        would otherwise carry their basin on for many frames).
    min_share : the fin colour counts when its pixels cover at least this share of the
        fin's area in half the learning frames.
    min_spread : a colour whose ratios to the floor's channels differ by less than this
        factor is a darkened floor (shadow, caustics), unless it is darker than half
        ``shadow_min``.
    """

    fin_area_px: float
    shadow_min: float = 0.4
    learn_frames: int = 30
    min_share: float = 0.08
    min_spread: float = 1.5
    colour: np.ndarray | None = None
    decided: bool = False
    _counts: list[int] = field(default_factory=list)
    _samples: list[np.ndarray] = field(default_factory=list)
    _floors: list[np.ndarray] = field(default_factory=list)
    _pending: list[_Pending] = field(default_factory=list)

    @property
    def active(self) -> bool:
        """Still learning, or a fin colour was found (else the pixels are the body's)."""
        return not self.decided or self.colour is not None

    def pixels(self, bp: BodyPixels) -> FitPixels:
        """The frame's pixels with the fin's coverage (unchanged until the colour is
        known, and for a trial whose fin has no colour of its own)."""
        if self.colour is None:
            return bp.px
        return with_fin(bp, self.colour, self.shadow_min)

    def fit(self, fitter: BodyFitter, bp: BodyPixels, slot: int,
            head: tuple[float, float, float], tip: tuple[float, float],
            bg=None) -> ChainFit:  # fmt: skip
        """``fitter``'s chain of the frame ``bp`` (:meth:`BodyFitter.fit`).  When the
        learning frames reveal a fin colour, the fitter is reset and those frames are
        fitted again in order, their floor completed from the background model ``bg``
        (when given); their :class:`ChainFit` objects are updated in place."""
        if self.decided:
            return fitter.fit(self.pixels(bp), slot, head, tip)
        self.learn(bp)
        f = fitter.fit(bp.px, slot, head, tip)
        self._pending.append(_Pending(bp, int(slot), head, tip, f))
        if self.decided:
            if self.colour is not None:
                fitter.reset()
                for p in self._pending:
                    if bg is not None:
                        p.bp.fill_floor(bg)
                    again = fitter.fit(self.pixels(p.bp), p.slot, p.head, p.tip)
                    vars(p.fit).update(vars(again))
            self._pending = []
        return f

    def learn(self, bp: BodyPixels) -> None:
        """Collect the frame's candidate fin pixels (valid, not body, darker than any
        shadow); decide after ``learn_frames`` frames."""
        if self.decided:
            return
        px, n = bp.px, bp.n_roi
        body = np.zeros(px.x.size, np.float32)
        body[:n] = px.soft[:n]
        k = darkness(bp.colour, bp.floor)
        cand = px.valid & (body < _NOT_BODY) & (k < self.shadow_min)
        if bp.known is not None:
            cand &= bp.known
        self._counts.append(int(cand.sum()))
        if cand.any():
            kc = k[cand]
            core = kc <= np.median(kc)  # the darker half: the fin's fully covered pixels
            self._samples.append(bp.colour[cand][core])
            self._floors.append(bp.floor[cand][core])
        if len(self._counts) >= self.learn_frames:
            self.colour = self._decide()
            self.decided = True
            self._samples, self._floors = [], []

    def _decide(self) -> np.ndarray | None:
        """The learned fin colour, or None (too few candidates, or a darkened floor)."""
        if not self._samples or np.median(self._counts) < self.min_share * self.fin_area_px:
            return None
        c = np.median(np.vstack(self._samples), axis=0).astype(float)
        f = np.median(np.vstack(self._floors), axis=0).astype(float)
        ratio = c / np.maximum(f, 1.0)
        spread = float(ratio.max() / max(ratio.min(), 1e-6))
        k = float(c @ f / max(f @ f, 1e-6))
        if spread < self.min_spread and k >= 0.5 * self.shadow_min:
            return None
        return c


def with_fin(bp: BodyPixels, fin: np.ndarray, shadow_min: float) -> FitPixels:
    """``bp``'s pixels whose coverage is at least the fin's (:func:`fin_coverage`, snapped
    to 0 / 1 within 0.1 of them: the floor's caustic noise is no partial fin, and a pixel
    strictly between 0 and 1 enters every fit's pixels), and where a shadow could have
    made the pixel as well (not body, darkened within the shadows' range, a little
    fin-like) not usable; a pixel whose floor is not known keeps its body coverage."""
    px = bp.px
    soft = np.empty(px.x.size, np.float32)
    valid = np.empty(px.x.size, np.bool_)
    known = np.zeros(0, np.bool_) if bp.known is None else bp.known
    bound = np.zeros(0, np.int8) if px.bound is None else px.bound.copy()
    fin_pixels(bp.colour, bp.floor, np.asarray(fin, np.float32), px.soft, px.valid,
               int(bp.n_roi), known, float(shadow_min), _FLOOR_LIKE, _AMBIGUOUS_MIN,
               _NOT_BODY, soft, valid, bound)  # fmt: skip
    return replace(px, soft=soft, valid=valid, bound=None if px.bound is None else bound)


def fin_area_px(grid: np.ndarray, cell_m: float, mpp: float) -> float:
    """The fin's area in work pixels from its link's signed-distance grid (> 0 inside)
    of ``cell_m`` cells, at ``mpp`` metres per work pixel."""
    return float(np.count_nonzero(np.asarray(grid) > 0)) * cell_m**2 / max(mpp, 1e-12) ** 2


def fin_evidence(model: BodyModel, mpp: float, shadow_min: float, learn_frames: int
                 ) -> FinColour:  # fmt: skip
    """A :class:`FinColour` for the chain ``model`` (its last link is the fin)."""
    area = fin_area_px(model.grid[3], model.cell, mpp)
    if not math.isfinite(area) or area <= 0:
        area = 1.0
    return FinColour(fin_area_px=area, shadow_min=float(shadow_min),
                     learn_frames=int(learn_frames))  # fmt: skip
