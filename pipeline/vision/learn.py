"""Step 1: learn the background and the fish's appearance from the first seconds.

* background: per-pixel median / MAD over ``background.samples`` frames
  (:mod:`pipeline.vision.background`), with the fish masked out of the samples where it
  is found, iteratively (which also finds it where it rested);
* appearance, learned from the data (no renderer colours): the fish is the elongated
  fish-sized blob that recurs with the same colour difference in the samples; its
  difference to the floor, whitened by the floor's own variability (caustics, drift:
  mostly brightness changes), gives the contrast direction ``d`` -- brightness for a
  dark robot on a light floor, mostly chromaticity for a coloured robot on blue.

:func:`learn` returns a :class:`Learned`; :func:`coarse_candidates` is also the global
search of the follower (:mod:`.follow`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.vision._kernels import foreground
from pipeline.vision.background import BackgroundModel, lowres_view
from pipeline.vision.kernel_params import ForegroundParams
from pipeline.vision.options import VisionOptions
from pipeline.vision.pose import Appearance
from pipeline.vision.scene import Scene, full_image, work_view

_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
#: relative noise of the shadow model in the foreground kernel (compression, uneven light)
SHADOW_SPREAD = 0.04
#: rounds of the iterative fish exclusion at most (it stops when no new sample is found)
EXCLUSION_ROUNDS = 8


@dataclass
class Candidate:
    """A fish-like blob of the low-resolution search."""

    centroid: tuple[float, float]  # frame px (stored resolution)
    bbox: tuple[int, int, int, int]
    area_px: float
    elong: float
    delta: np.ndarray
    mask: np.ndarray | None = None  # low-resolution component mask (uint8) ...
    mask_origin: tuple[int, int] = (0, 0)  # ... and its top-left corner, low-res px


@dataclass
class Learned:
    """What the learning step found (see the module docstring).

    Attributes
    ----------
    found : the fish was found in at least two samples (else nothing below is set).
    buffer_travel_m : how far the fish got during the learning window, m.
    bg, lo : background model at work and at low resolution.
    app : the fish's appearance (contrast direction, colour, kernel parameters).
    elong_ref : the fish's typical elongation in the samples.
    learn_area : the fish's area in the samples, work px (anchors the running area
        reference while the first tracked frames may all be cut by glare).
    sample_idx : the learning window's frames that became background samples.
    n_sample_fish : samples the fish was found in.
    sample_ids : ``id`` of every sample frame (such frames are not handed back to the
        decoder while they are samples).
    """

    found: bool
    buffer_travel_m: float = 0.0
    bg: BackgroundModel | None = None
    lo: BackgroundModel | None = None
    app: Appearance | None = None
    elong_ref: float = float("nan")
    learn_area: float = float("nan")
    sample_idx: np.ndarray | None = None
    n_sample_fish: int = 0
    sample_ids: set[int] = field(default_factory=set)
    _strict: Appearance | None = field(default=None, init=False, repr=False)

    def strict_app(self, opts: VisionOptions) -> Appearance:
        """The appearance with a stricter silhouette level (cuts off a joined shadow)."""
        if self._strict is None:
            app = self.app
            s = app.settings
            strict = dataclasses.replace(
                s, a_bin=min(0.9, s.a_bin + 0.25),  # silhouette level
                shadow_min=max(s.shadow_min, 0.8 - 0.5 * opts.silhouette.max_shadow))
            self._strict = Appearance(d=app.d, fish=app.fish, delta=app.delta,
                                      params=strict.pack(), area_m2=app.area_m2, snr=app.snr)
        return self._strict


def foreground_params(opts: VisionOptions, *, shadow_min: float = 0.45, glare_on: bool = True,
                      den_min: float = 5.0, a_bin: float | None = None,
                      veto_dark: bool = False) -> np.ndarray:  # fmt: skip
    """The foreground kernel's packed parameters from the options and the learned ones."""
    s = opts.silhouette
    return ForegroundParams(
        noise_floor=s.noise_floor, noise_floor_d=s.noise_floor, t_any=s.t_any, t_d=s.t_d,
        a_bin=s.a_bin if a_bin is None else a_bin, shadow_min=shadow_min,
        shadow_spread=SHADOW_SPREAD, glare_tau=s.glare_tau, glare_on=glare_on,
        den_min=den_min, veto_dark=veto_dark).pack()  # fmt: skip


def coarse_candidates(
    frame: np.ndarray, lo: BackgroundModel, step: int, app: Appearance, nominal_px: float,
    *, spatial: bool = False,
) -> list[Candidate]:
    """Fish-sized blobs of a whole frame at low resolution (every ``step``-th pixel).

    With ``spatial`` the background is the frame itself, median-filtered over ~3 fish
    widths (which removes the fish but keeps the floor's coarse pattern), and the noise
    a global robust scale: the fallback for a fish that hardly moves, which a temporal
    median cannot separate from the floor.
    """
    view = lowres_view(full_image(frame), step)
    h, w = view.shape[:2]
    alpha = np.empty((h, w), np.float32)
    fg = np.empty((h, w), np.uint8)
    gl = np.empty((h, w), np.uint8)
    if spatial:
        width_lo = math.sqrt(nominal_px / 5.5) / step  # ~ body width in low-res px
        k = int(2 * round(1.5 * width_lo) + 1)
        med = cv2.medianBlur(np.ascontiguousarray(view), max(3, min(k, 99))).astype(np.float32)
        resid = np.abs(view.astype(np.float32) - med).reshape(-1, 3)
        scale = np.median(resid, axis=0) / 1.4826  # MAD-like: the kernel multiplies back
        madc = np.broadcast_to(scale.astype(np.float32), (h, w, 3)).copy()
        madd = np.full((h, w), float(np.mean(scale)), np.float32)
    else:
        med, madc, madd = lo.med, lo.madc, lo.madd
    foreground(view, med, madc, madd, app.d, app.fish, app.params, alpha, fg, gl)
    # the coarse search needs no hysteresis: clearly fish-like pixels only
    fgc = cv2.morphologyEx((fg == 2).astype(np.uint8), cv2.MORPH_CLOSE, _K3)
    n, lab, stats, cents = cv2.connectedComponentsWithStats(fgc, connectivity=8)
    return [c for k in range(1, n)
            if (c := _candidate(view, med, lab, stats, cents, k, step, nominal_px)) is not None]


def _candidate(view: np.ndarray, med: np.ndarray, lab: np.ndarray, stats: np.ndarray,
               cents: np.ndarray, k: int, step: int, nominal_px: float
               ) -> Candidate | None:  # fmt: skip
    """Component ``k`` of the low-resolution labels as a candidate (None: not fish-sized)."""
    s2 = step * step
    o = step // 2
    area = stats[k, cv2.CC_STAT_AREA] * s2
    if area < 0.25 * nominal_px or area > 4.0 * nominal_px:
        return None
    x, y, bw, bh = (int(v) for v in stats[k, :4])
    sub = lab[y : y + bh, x : x + bw] == k
    m = cv2.moments(sub.astype(np.uint8), binaryImage=True)
    mu20, mu02, mu11 = m["mu20"], m["mu02"], m["mu11"]
    tr = mu20 + mu02
    det = math.sqrt(max((mu20 - mu02) ** 2 + 4 * mu11 * mu11, 0.0))
    l1, l2 = (tr + det) / 2, max((tr - det) / 2, 1e-9)
    elong = math.sqrt(l1 / l2)
    pix = view[y : y + bh, x : x + bw][sub].astype(np.float32)
    bgp = med[y : y + bh, x : x + bw][sub]
    delta = np.median(pix - bgp, axis=0)
    cx, cy = cents[k]
    return Candidate(
        centroid=(cx * step + o, cy * step + o),
        bbox=(x * step + o - step, y * step + o - step,
              (x + bw) * step + o + step, (y + bh) * step + o + step),  # fmt: skip
        area_px=float(area),
        elong=elong,
        delta=delta.astype(np.float64),
        mask=sub.astype(np.uint8),
        mask_origin=(x, y),
    )


def feature_distance(c: Candidate, delta: np.ndarray, area: float,
                     elong: float | None = None) -> float:  # fmt: skip
    """Dissimilarity of a candidate to the fish: colour difference, area, elongation."""
    f = (np.linalg.norm(c.delta - delta) / max(np.linalg.norm(delta), 1.0)
         + abs(math.log(max(c.area_px, 1.0) / max(area, 1.0))))  # fmt: skip
    if elong is not None:
        f += abs(math.log(max(c.elong, 1.0) / max(elong, 1.0)))
    return float(f)


def learn(scene: Scene, opts: VisionOptions, frames: list[np.ndarray],
          warnings: list[str]) -> Learned:  # fmt: skip
    """Background model and fish appearance from the buffered first frames.

    Iterative fish exclusion: the plain median contains the fish wherever it rested in
    most samples (a trial starts from rest; short clips).  Once the fish is found in some
    samples, the background is re-estimated from those samples only, each with the fish
    masked out: there the floor is visible where the fish rested in the other samples, so
    the fish is found in them too.  Repeat until no new sample is found; finally every
    sample contributes, each with its fish masked out.  ``warnings`` gets what the user
    should know (a fish brighter than the floor in every channel).
    """
    n = len(frames)
    ns = max(5, min(opts.background.samples, n))
    idx = np.unique(np.linspace(0, n - 1, ns).round().astype(int))
    samples = [full_image(work_view(frames[i], scene.bin)) for i in idx]
    bg = BackgroundModel(samples, tile=16)
    lo = bg.lowres(scene.step)
    lo.compute_all()
    chosen = _exclude_fish(scene, opts, samples, bg, lo)
    if sum(c is not None for c in chosen) < 2:
        return Learned(found=False, buffer_travel_m=0.0)
    app = _appearance(scene, opts, samples, lo, chosen, warnings)
    found = [c for c in chosen if c is not None]
    bg.set_direction(app.d)
    lo.set_direction(app.d)
    lo.compute_all()
    # how far the fish got during the buffer: the background where it rested is only
    # reliable once it has left (checked by the caller)
    pts = np.array([c.centroid for c in found])
    return Learned(
        found=True,
        buffer_travel_m=float(np.max(np.hypot(*(pts - pts[0]).T))) * scene.geo.mpp,
        bg=bg, lo=lo, app=app,
        elong_ref=float(np.median([c.elong for c in found])),
        learn_area=float(np.median([c.area_px for c in found])),
        sample_idx=idx, n_sample_fish=len(found),
        sample_ids={id(sm) for sm in bg.samples},
    )  # fmt: skip


def _exclude_fish(scene: Scene, opts: VisionOptions, samples: list[np.ndarray],
                  bg: BackgroundModel, lo: BackgroundModel) -> list[Candidate | None]:  # fmt: skip
    """The fish in each sample (None: not found), masked out of the background."""
    generic = Appearance(d=np.zeros(3), fish=np.zeros(3), delta=np.zeros(3),
                         params=foreground_params(opts), area_m2=float("nan"))  # fmt: skip
    chosen: list[Candidate | None] = [None] * len(samples)
    for _round in range(EXCLUSION_ROUNDS):
        found = _find_in_samples(scene, samples, lo, generic, near=chosen)
        spatial = _round == 0 and sum(c is not None for c in found) < 2
        if spatial:
            # the fish hardly moved: find it against the frames' own spatial median
            found = _find_in_samples(scene, samples, lo, generic, spatial=True)
        new = [k for k, c in enumerate(found) if c is not None and chosen[k] is None]
        # a detection never shrinks: against a still-contaminated median only parts
        # of a resting fish stand out
        chosen = [f if f is not None and (c is None or f.area_px >= 0.8 * c.area_px) else c
                  for f, c in zip(found, chosen, strict=True)]  # fmt: skip
        if sum(c is not None for c in chosen) < 1:
            break
        if spatial and sum(c is not None for c in chosen) >= 2:
            # provisional contrast direction: where the fish was in every sample, the
            # least fish-like sample along it is taken as the floor
            dprov = np.median(np.stack([c.delta for c in chosen if c is not None]), axis=0)
            if np.linalg.norm(dprov) > 1e-6:
                bg.set_direction(dprov / np.linalg.norm(dprov))
                lo.set_direction(bg.d)
        _set_exclusions(scene, opts, bg, chosen, only_found=True)
        lo.compute_all()
        if not new and _round > 0:
            break
    _set_exclusions(scene, opts, bg, chosen, only_found=False)
    lo.compute_all()
    return chosen


def _set_exclusions(scene: Scene, opts: VisionOptions, bg: BackgroundModel,
                    chosen: list[Candidate | None], *, only_found: bool) -> None:  # fmt: skip
    """Mask the fish (box + margin for the shadow) out of the samples where it was found.

    With ``only_found`` (and at least 3 found) the other samples are left out
    entirely: where the fish rests they would put it into the median.
    """
    bg.reset_exclusions()
    found = [c for c in chosen if c is not None]
    # where an unfound fish can be: near the path of the found ones
    reach = 0.6 / scene.geo.mpp
    if found:
        box = (min(c.bbox[0] for c in found) - reach, min(c.bbox[1] for c in found) - reach,
               max(c.bbox[2] for c in found) + reach, max(c.bbox[3] for c in found) + reach)
    typical = float(np.median([c.area_px for c in found])) if found else 0.0
    L, Wt = scene.geo.tank_size_m
    for k, c in enumerate(chosen):
        if c is not None:
            # partial: smaller than the typical detection, and not because a tank wall
            # cuts it (there the fish's full length is not where the axis points)
            u = int(np.clip(c.centroid[0], 0, scene.W - 1))
            v = int(np.clip(c.centroid[1], 0, scene.H - 1))
            xw, yw = float(scene.X[v, u]), float(scene.Y[v, u])
            away = min(xw, L - xw, yw, Wt - yw) > 0.6 * scene.body_length
            partial = c.area_px < 0.85 * typical and away
            levels, origin = _exclusion_mask(scene, opts, c, partial=partial)
            bg.exclude_levels(k, levels, origin)
        elif only_found and len(found) >= 3:
            bg.exclude(k, *box, level=0)


def _exclusion_mask(scene: Scene, opts: VisionOptions, c: Candidate,
                    partial: bool = False) -> tuple[np.ndarray, tuple[int, int]]:  # fmt: skip
    """Full-resolution validity levels around a candidate and their origin: 0 on the
    fish (+ blur margin), 1 up to ``exclusion_margin_m`` (shadow zone), 2 beyond.

    A coarse detection may hold only part of the fish (the body split at a caustic or a
    thin, faint stretch): the rest would stay in the sample and contaminate the median
    and MAD exactly where the fish swims next (the head then vanishes from the
    foreground and the silhouette is cut).  For a detection smaller than the typical one
    (``partial``) the blob's major axis is extended to a body length both ways and
    masked too.
    """
    step = scene.step
    mpp = scene.geo.mpp
    o = step // 2
    mask = c.mask
    r_near = 0.03 / mpp + 2.0
    r_far = max(opts.background.exclusion_margin_m / mpp, r_near + 1.0)
    half_len = 0.55 * scene.body_length / mpp if partial else 0.0
    pad = int(math.ceil(r_far + half_len)) + 1
    up = cv2.resize(mask, (mask.shape[1] * step, mask.shape[0] * step),
                    interpolation=cv2.INTER_NEAREST)  # fmt: skip
    up = cv2.copyMakeBorder(up, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    mom = cv2.moments(up, binaryImage=True)
    if partial and mom["m00"] > 0:
        mx, my = mom["m10"] / mom["m00"], mom["m01"] / mom["m00"]
        ang = 0.5 * math.atan2(2 * mom["mu11"], mom["mu20"] - mom["mu02"])
        ex, ey = half_len * math.cos(ang), half_len * math.sin(ang)
        width = max(3, int(round(0.05 / mpp)))
        cv2.line(up, (int(round(mx - ex)), int(round(my - ey))),
                 (int(round(mx + ex)), int(round(my + ey))), 1, width)  # fmt: skip
    dist = cv2.distanceTransform((up == 0).astype(np.uint8), cv2.DIST_L2, 3)
    x0 = c.mask_origin[0] * step + o - step // 2 - pad
    y0 = c.mask_origin[1] * step + o - step // 2 - pad
    levels = np.where(dist <= r_near, 0, np.where(dist <= r_far, 1, 2)).astype(np.uint8)
    return levels, (x0, y0)


def _find_in_samples(scene: Scene, samples: list[np.ndarray], lo: BackgroundModel,
                     app: Appearance, near: list[Candidate | None] | None = None,
                     spatial: bool = False) -> list[Candidate | None]:  # fmt: skip
    """The fish in each sample: first the fish-sized elongated blob (nearest a former
    detection), then, with two or more found, the blob most like them."""
    cands = [coarse_candidates(s, lo, scene.step, app, scene.nominal_px, spatial=spatial)
             for s in samples]  # fmt: skip
    best: list[Candidate | None] = []
    for k, cs in enumerate(cands):
        ok = [c for c in cs if c.elong >= 1.6 and 0.3 <= c.area_px / scene.nominal_px <= 3.0]
        if near is not None and near[k] is not None:
            ref = near[k].centroid
            ok = [c for c in ok if math.hypot(c.centroid[0] - ref[0],
                                              c.centroid[1] - ref[1]) < 0.3 / scene.geo.mpp]
        best.append(min(ok, key=lambda c: abs(math.log(c.area_px / scene.nominal_px)))
                    if ok else None)  # fmt: skip
    found = [c for c in best if c is not None]
    if len(found) < 2:
        return best
    delta = np.median(np.stack([c.delta for c in found]), axis=0)
    area = float(np.median([c.area_px for c in found]))
    out: list[Candidate | None] = []
    for cs in cands:
        ok = [c for c in cs if c.elong >= 1.4]
        if not ok:
            out.append(None)
            continue
        c = min(ok, key=lambda c: feature_distance(c, delta, area))
        out.append(c if feature_distance(c, delta, area) < 0.8 else None)
    return out


def _appearance(scene: Scene, opts: VisionOptions, samples: list[np.ndarray],
                lo: BackgroundModel, chosen: list[Candidate | None],
                warnings: list[str]) -> Appearance:  # fmt: skip
    """Fish colour, contrast direction and kernel parameters from the samples."""
    F, B = _fish_and_floor_pixels(scene, opts, samples, lo, chosen)
    s = opts.silhouette
    delta = np.median(F - B, axis=0)
    fish = np.median(F, axis=0)
    cov = _floor_covariance(scene, opts, samples, lo)
    # Fisher direction, shrunk towards the plain difference: the floor's pooled
    # covariance is only a rough model of per-pixel caustics and of the codec's
    # coarser chroma, so trusting it fully over-weights chromaticity
    d = np.linalg.solve(cov + np.trace(cov) / 3 * np.eye(3), delta)
    d /= max(np.linalg.norm(d), 1e-12)
    if d @ delta < 0:
        d = -d
    den = (F - B) @ d
    den_typ = float(np.median(den))
    snr = float(delta @ d / math.sqrt(max(d @ cov @ d, 1e-12)))
    # The any-channel test must not take shadows (a uniform darkening of the floor,
    # deepest where a caustic is dark at the same time) for the fish; the fish's own
    # body is found along d whatever its brightness ratio.
    shadow_min = 1.0 - min(0.95, 1.5 * s.max_shadow)
    glare_on = not bool(np.all(delta > 0))
    if not glare_on:
        warnings.append(
            "the fish is brighter than the floor in every channel: glare cannot be told "
            "from the fish by colour (glare rejection by shape only)"
        )
    # A shadow darkens the floor by up to max_shadow; seen along d it looks like
    # alpha = max_shadow (B . d) / ((B - C) . d).  The binary silhouette must lie above
    # that level or the shadow's core joins the fish (the soft band still places the
    # outline with sub-pixel accuracy).
    b_typ = np.median(B, axis=0)
    a_shadow = float(s.max_shadow * (b_typ @ d) / min((b_typ - fish) @ d, -1e-9))
    a_shadow = max(0.0, a_shadow)
    a_bin = float(np.clip(a_shadow + 0.1, s.a_bin, 0.85))
    params = foreground_params(opts, shadow_min=shadow_min, glare_on=glare_on,
                               den_min=max(0.25 * den_typ, 3.0), a_bin=a_bin,
                               veto_dark=bool(np.any(delta > 10.0)))  # fmt: skip
    return Appearance(d=d, fish=fish, delta=delta, params=params,
                      area_m2=float("nan"), snr=snr)  # fmt: skip


def _fish_and_floor_pixels(scene: Scene, opts: VisionOptions, samples: list[np.ndarray],
                           lo: BackgroundModel, chosen: list[Candidate | None]
                           ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The fish's core pixels in the samples it was found in, and the background's there."""
    s = opts.silhouette
    step = scene.step
    o = step // 2
    fish_pix, bg_pix = [], []
    for smp, c in zip(samples, chosen, strict=True):
        if c is None:
            continue
        view = lowres_view(smp, step)
        x0, y0, x1, y1 = ((v - o) // step for v in c.bbox)
        x0, y0 = max(0, x0), max(0, y0)
        sub = view[y0:y1, x0:x1].astype(np.float32)
        med = lo.med[y0:y1, x0:x1]
        sig = 1.4826 * lo.madc[y0:y1, x0:x1] + s.noise_floor
        z = (np.abs(sub - med) / sig).max(axis=2)
        m = (z > s.t_any).astype(np.uint8)
        if m.size == 0:
            continue
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n <= 1:
            continue
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        core = cv2.erode((lab == k).astype(np.uint8), _K3) > 0
        if core.sum() < 3:
            core = lab == k
        fish_pix.append(sub[core])
        bg_pix.append(med[core])
    return (np.concatenate(fish_pix).astype(np.float64),
            np.concatenate(bg_pix).astype(np.float64))  # fmt: skip


def _floor_covariance(scene: Scene, opts: VisionOptions, samples: list[np.ndarray],
                      lo: BackgroundModel) -> np.ndarray:  # fmt: skip
    """Floor variability: covariance of the samples' differences to the median at
    fish-free pixels (spikes aside), plus the noise floor."""
    nf = opts.silhouette.noise_floor
    rng = np.random.default_rng(0)
    es = []
    for k, smp in enumerate(samples):
        view = lowres_view(smp, scene.step)
        valid = lo.valid_mask(k) >= 2
        yy, xx = np.nonzero(valid)
        if yy.size == 0:
            continue
        pick = rng.choice(yy.size, size=min(4000, yy.size), replace=False)
        e = view[yy[pick], xx[pick]].astype(np.float64) - lo.med[yy[pick], xx[pick]]
        sig = 1.4826 * lo.madc[yy[pick], xx[pick]] + nf
        keep = (np.abs(e) / sig).max(axis=1) < 4.0  # spikes (glitter) are not "floor"
        es.append(e[keep])
    E = np.concatenate(es) if es else np.zeros((0, 3))
    cov = np.cov(E.T) if len(E) > 10 else np.eye(3)
    return cov + nf**2 * np.eye(3)
