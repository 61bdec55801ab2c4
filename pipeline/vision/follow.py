"""Step 2: follow the target, frame by frame, as the frames arrive.

Per frame: region of interest around the predicted position (a global search at low
resolution when there is no prediction), soft mask and pose
(:func:`pipeline.vision.pose.measure_frame`); the heading's sign is carried by continuity
(checked by :mod:`.head_tail`).  Running references (blob area, the head window's shape,
the nose offset) are updated from the frames measured so far, and the frames whose head
may be compromised keep their fit pixels for the recovery (:mod:`.recovery`); with
``recovery.refine_every_ok`` the frames in clear view are fitted with the head template as
they arrive (:mod:`._ok_fits`).  All that changes from frame to frame is in
:class:`TargetState`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.robot import RobotDescription, default_robot, link_outlines
from pipeline.vision._fit_worker import FitWorker
from pipeline.vision._ok_fits import OkFits, censored_fit
from pipeline.vision._seek_slots import seeking_slots
from pipeline.vision._speculative import SpeculativeFits
from pipeline.vision.body_evidence import BodyPixels, FinColour, body_pixels, fin_evidence
from pipeline.vision.body_fit import BodyFitter, BodyModel
from pipeline.vision.body_harmonic import HarmonicStart
from pipeline.vision.learn import Candidate, Learned, coarse_candidates, feature_distance
from pipeline.vision.options import FlagOptions, VisionOptions
from pipeline.vision.pose import Appearance, Measurement, measure_frame, nose_offset
from pipeline.vision.scene import Scene, expand, full_image, work_view
from pipeline.vision.template import FitPixels
from pipeline.vision.video import open_stream, pyav_available

#: ``(slot, measurement, pixels thunk)`` of a clear frame kept for the head template
KeptFrame = tuple[int, Measurement, Callable[[], FitPixels]]
#: tracked frames after which the running area reference is recomputed (then every 200)
AREA_REFERENCE_AT = (5, 20, 60)
#: clear frames after which the running head-window reference is recomputed (then every 200)
WINDOW_REFERENCE_AT = (15, 60)
#: frames after which the running nose calibration is recomputed
NOSE_CALIBRATION_AT = (10, 40, 150)
#: frames a lost fish may be away and still be looked for around its last box
NEAR_SEARCH_FRAMES = 3


@dataclass
class TargetState:
    """The target's running state while it is followed (all that one frame changes).

    Attributes
    ----------
    last, last_slot : the last measurement and its frame.
    vel, vel_w : its velocity, frame px and world m per frame (0 after a gap).
    seg_start : first frame of the current track segment (heading carried from there).
    areas, ref_area : blob areas so far and their running median (None: too few).
    win, win_ref : head-window (area, lateral std) of frames in clear view, and the
        running reference with its tolerances (None: too few).
    pool : measurements whose nose samples calibrate the running nose offset.
    nose_est : head-window centroid -> nose, m (places J1 for the fin-tip search).
    bank_next : the background sample a tracked frame replaces next.
    template_frames, calib : clear frames that teach the head template and that
        calibrate its fit; used at the end only if the frame's measurement still stands
        (a head-tail correction replaces it).
    """

    nose_est: float
    last: Measurement | None = None
    last_slot: int = -(10**9)
    vel: tuple[float, float] = (0.0, 0.0)
    vel_w: tuple[float, float] = (0.0, 0.0)
    seg_start: int = -1
    areas: list[float] = field(default_factory=list)
    ref_area: float | None = None
    win: list[tuple[float, float]] = field(default_factory=list)
    win_ref: tuple[tuple[float, float], tuple[float, float]] | None = None
    pool: list[Measurement] = field(default_factory=list)
    bank_next: int = 0
    template_frames: list[KeptFrame] = field(default_factory=list)
    calib: list[KeptFrame] = field(default_factory=list)


def max_gap_frames(opts: VisionOptions, fps: float) -> int:
    """``head_tail.max_gap_s`` in frames (at least one)."""
    return max(1, int(round(opts.head_tail.max_gap_s * fps)))


def window_reference(w: np.ndarray, flags: FlagOptions
                     ) -> tuple[tuple[float, float], tuple[float, float]]:  # fmt: skip
    """Typical head-window (area, lateral std) and the relative tolerances around them.

    ``w`` is (n, 2).  A tolerance is the option's, or six robust standard deviations of
    the trial's own scatter when that is larger (coarse pixels: a few hundred per fish).
    """
    w = w[np.all(np.isfinite(w), axis=1)]
    if w.size == 0:
        return (float("nan"), float("nan")), (np.inf, np.inf)
    med = np.median(w, axis=0)
    rel = np.abs(w / med - 1.0)
    rstd = 1.4826 * np.median(rel, axis=0)
    tol = (max(flags.window_area_tolerance, 6.0 * float(rstd[0])),
           max(flags.window_width_tolerance, 6.0 * float(rstd[1])))  # fmt: skip
    return (float(med[0]), float(med[1])), tol


class Follower:
    """Follows one target through a video: measures each frame, keeps its state.

    Parameters
    ----------
    scene, learned, opts
        the video's geometry, what the learning step found, the options.
    spec
        the recovery's fits done while the tracker waits for the decoder: told of every
        clear frame and candidate as they are measured.
    """

    def __init__(self, scene: Scene, learned: Learned, opts: VisionOptions,
                 spec: SpeculativeFits) -> None:  # fmt: skip
        self.scene = scene
        self.learned = learned
        self.opts = opts
        self.spec = spec
        self.state = TargetState(nose_est=opts.body.nose_offset_start_m)
        self.body = body_fitter(scene, opts)
        self.fin = fin_colour(self.body, scene, learned, opts)
        self.ok_fits = OkFits(scene.geo.mpp, censored_fit(opts.recovery),
                              enabled=opts.recovery.refine_every_ok)  # fmt: skip
        # the chain and template fits, in order, beside the tracking (results read after it)
        self.fits = FitWorker(enabled=opts.decoder.fit_thread)

    # ---- measuring one frame ----------------------------------------------------------
    def measure(self, frame: np.ndarray, roi: tuple[int, int, int, int],
                prior_px: tuple[float, float] | None, prior_u: tuple[float, float] | None,
                keep: bool, prior_c: tuple[float, float] | None = None,
                ) -> Measurement | None:  # fmt: skip
        """The fish in ``roi`` of a work frame (None: not found), with the running
        references; a head window grown by a shadow is measured again with the stricter
        silhouette, kept when that restores the rigid head's shape."""
        # Until the running reference exists (5 frames), the fish's area as seen in the
        # background samples: without one, the pieces a floor line cut the fish into are
        # not joined (docs/decisions/vision-learn-area-anchor.md).
        sc, st = self.scene, self.state
        ref_area = st.ref_area or self.learned.learn_area

        def run(app: Appearance, roi: tuple[int, int, int, int]
                ) -> tuple[Measurement | None, str]:  # fmt: skip
            return measure_frame(frame, roi, self.learned.bg, app, sc.X, sc.Y, sc.geo,
                                 area=sc.area, prior_px=prior_px, prior_u=prior_u,
                                 prior_c=prior_c,
                                 ref_area_px=ref_area, nose_offset_m=st.nose_est,
                                 keep_contour=keep,
                                 sat_level=self.opts.silhouette.sat_level)  # fmt: skip

        m, why = run(self.learned.app, roi)
        if why == "roi_border":
            grow = 0.3 * sc.body_length / sc.geo.mpp
            roi = expand(roi, grow, sc.W, sc.H)
            m, why = run(self.learned.app, roi)
        if m is not None and self.window_dev(m) > 1.0:
            # The head window is larger than the robot's: most often a shadow (or a floor
            # darker than the background median) joined the silhouette along one flank.
            # A stricter silhouette level cuts it off; the soft band still places the
            # outline.  Kept only when it restores the rigid head's shape.
            m2, _ = run(self.learned.strict_app(self.opts), roi)
            if m2 is not None and self.window_dev(m2) < self.window_dev(m):
                m = m2
        return m

    def fit_body(self, slot: int, m: Measurement, frame: np.ndarray | None = None) -> None:
        """Fit the robot's chain to the frame of ``m`` (its pixels while the frame is in
        memory; with the work ``frame``, a fin of its own colour is seen too); the result
        goes to ``m.chain``."""
        if self.body is None or m.fit_src is None or m.touches_frame:
            return
        sc = self.scene
        # the disk of pixels is centred on the body's middle, behind the head window
        back = 0.5 * sc.body_length - self.state.nose_est
        pad = int(math.ceil(0.25 * sc.body_length / sc.geo.mpp))
        bp = None
        if self.fin is not None and self.fin.active and frame is not None:
            bp = body_pixels(m, frame, self.learned.bg, sc.X, sc.Y, sc.area,
                             radius_m=0.6 * sc.body_length, back_m=back, pad_px=pad,
                             compute_floor=self.fin.colour is not None)  # fmt: skip
        off = self.state.nose_est - sc.head_cm
        head = (m.cx + off * m.ux, m.cy + off * m.uy, math.atan2(m.uy, m.ux))
        if bp is not None:
            if self.fin.decided:
                self.fits.submit(self._fit_fin, m, bp, slot, head)
                return
            # the colour's learning frames complete background tiles once it is found:
            # in order with the tracking, whose measurements read the same tiles
            self.fits.drain()
            self._fit_fin(m, bp, slot, head)
            return
        px = m.fit_src(1, radius_m=0.6 * sc.body_length, back_m=back, pad_px=pad)()
        self.fits.submit(self._fit_chain, m, px, slot, head)

    def _fit_fin(self, m: Measurement, bp: BodyPixels, slot: int,
                 head: tuple[float, float, float]) -> None:  # fmt: skip
        m.chain = self.fin.fit(self.body, bp, slot, head, (m.tipx, m.tipy), self.learned.bg)

    def _fit_chain(self, m: Measurement, px: FitPixels, slot: int,
                   head: tuple[float, float, float]) -> None:  # fmt: skip
        m.chain = self.body.fit(px, slot, head, (m.tipx, m.tipy))

    def measure_strict(self, frame: np.ndarray, roi: tuple[int, int, int, int],
                       prior_px: tuple[float, float], prior_u: tuple[float, float],
                       prior_c: tuple[float, float]) -> Measurement | None:  # fmt: skip
        """The fish in ``roi`` with the stricter silhouette only (the last try of a
        re-found frame)."""
        sc, st = self.scene, self.state
        m, _ = measure_frame(frame, roi, self.learned.bg, self.learned.strict_app(self.opts),
                             sc.X, sc.Y, sc.geo, area=sc.area, prior_px=prior_px,
                             prior_u=prior_u, prior_c=prior_c, ref_area_px=st.ref_area,
                             nose_offset_m=st.nose_est, keep_contour=True,
                             sat_level=self.opts.silhouette.sat_level)  # fmt: skip
        return m

    def window_dev(self, m: Measurement) -> float:
        """Head-window shape deviation from the trial's running reference, in tolerances
        (> 1: not the rigid head's shape); 0 until the reference exists."""
        ref = self.state.win_ref
        if ref is None:
            return 0.0
        (a, w), (ta, tw) = ref
        da = abs(m.win_area_m2 / a - 1.0) / ta
        dw = abs(m.win_width_m / w - 1.0) / tw
        return float(max(da, dw)) if math.isfinite(da + dw) else 0.0

    def _global(self, frame: np.ndarray, last: Measurement | None, gap_s: float
                ) -> Candidate | None:  # fmt: skip
        """The most fish-like blob of the whole frame (None: nothing fish-like enough)."""
        sc, ln = self.scene, self.learned
        cands = coarse_candidates(frame, ln.lo, sc.step, ln.app, sc.nominal_px)
        cands = [c for c in cands if c.elong >= 1.4]
        if not cands:
            return None
        area = self.state.ref_area if self.state.ref_area else sc.nominal_px

        def cost(c: Candidate) -> float:
            f = feature_distance(c, ln.app.delta, area, ln.elong_ref)
            if last is not None:
                # the robot swims < 1.5 m/s: far candidates are penalised, not excluded
                reach = (0.3 + 1.5 * gap_s) / sc.geo.mpp
                dd = math.hypot(c.centroid[0] - last.centroid_px[0],
                                c.centroid[1] - last.centroid_px[1])  # fmt: skip
                f += max(0.0, dd / reach - 1.0)
            return f

        best = min(cands, key=cost)
        return best if cost(best) < 1.5 else None

    def track_frame(self, slot: int, raw: np.ndarray) -> Measurement | None:
        """Track one frame (frames in order); the fish's measurement or None (lost)."""
        sc, st = self.scene, self.state
        frame = work_view(raw, sc.bin)
        last = st.last
        gap = int(slot - st.last_slot)
        margin0 = sc.roi_margin
        meas = None
        prior_u = (last.ux, last.uy) if last is not None and gap <= self.max_gap else None
        if last is not None and gap <= NEAR_SEARCH_FRAMES:
            vel, vel_w = st.vel, st.vel_w
            shift = (vel[0] * gap, vel[1] * gap)
            roi = expand(last.bbox, margin0 + 0.5 * math.hypot(*shift), sc.W, sc.H, shift)
            pred = (last.centroid_px[0] + shift[0], last.centroid_px[1] + shift[1])
            pc = (last.cx + vel_w[0] * gap, last.cy + vel_w[1] * gap)
            meas = self.measure(frame, roi, pred, prior_u, True, pc)
        if meas is None:
            cand = self._global(frame, last, gap / sc.fps if last is not None else 0.0)
            if cand is not None:
                roi = expand(cand.bbox, margin0, sc.W, sc.H)
                meas = self.measure(frame, roi, cand.centroid, prior_u, True)
        if meas is None:
            return None
        if last is not None and gap <= NEAR_SEARCH_FRAMES:
            st.vel = ((meas.centroid_px[0] - last.centroid_px[0]) / gap,
                      (meas.centroid_px[1] - last.centroid_px[1]) / gap)  # fmt: skip
            st.vel_w = ((meas.cx - last.cx) / gap, (meas.cy - last.cy) / gap)
        else:
            st.vel = st.vel_w = (0.0, 0.0)
        if prior_u is None:
            st.seg_start = int(slot)
        st.last, st.last_slot = meas, int(slot)
        self._update_references(meas)
        self.fit_body(int(slot), meas, frame)
        self._keep_fit_pixels(slot, meas)
        return meas

    @property
    def max_gap(self) -> int:
        """Frames across which the heading's sign is carried."""
        return max_gap_frames(self.opts, self.scene.fps)

    def _update_references(self, meas: Measurement) -> None:
        """The running area, head-window and nose references, with this frame."""
        st, fl = self.state, self.opts.flags
        learn_area = self.learned.learn_area
        st.areas.append(meas.area_px)
        if len(st.areas) in AREA_REFERENCE_AT or len(st.areas) % 200 == 0:
            a = np.asarray(st.areas)
            near = a[(a > 0.5 * learn_area) & (a < 2.0 * learn_area)]
            st.ref_area = float(np.median(near)) if near.size >= 5 else learn_area
        if (meas.glare_frac <= fl.reflection_glare_frac
                and meas.washed_frac <= fl.washed_frac and not meas.touches_frame
                and math.isfinite(meas.win_area_m2 + meas.win_width_m)):  # fmt: skip
            st.win.append((meas.win_area_m2, meas.win_width_m))
            if len(st.win) in WINDOW_REFERENCE_AT or len(st.win) % 200 == 0:
                st.win_ref = window_reference(np.asarray(st.win), fl)
        st.pool.append(meas)
        if len(st.pool) in NOSE_CALIBRATION_AT:
            # running nose calibration (places J1 for the fin-tip search)
            est = nose_offset(np.concatenate([m.nose_s for m in st.pool]),
                              np.concatenate([m.nose_t for m in st.pool]),
                              np.concatenate([m.nose_a for m in st.pool]), self.scene.geo.mpp)
            if math.isfinite(est):
                st.nose_est = est

    # ---- fit pixels for the recovery --------------------------------------------------
    def keep_refound(self, m: Measurement) -> None:
        """Keep the fit pixels of a frame found after tracking (flagged until its
        head-template fit recovers it); none when its blob touches the frame."""
        src, m.fit_src = m.fit_src, None
        if src is not None and not m.touches_frame:
            m.fit_px = self.candidate_pixels(src)

    def maybe_affected(self, meas: Measurement) -> bool:
        """Whether the trial's flags may call the frame's head compromised (glare, a
        washed-out ring, a head window off the rigid head's shape, an odd blob area): a
        superset of them by the running references (the trial's are known at the end);
        before the running window reference exists every frame may be (its shape cannot
        be judged yet)."""
        fl, st = self.opts.flags, self.state
        ratio = meas.area_px / st.ref_area if st.ref_area else 1.0
        return (st.win_ref is None
                or meas.glare_frac > 0.5 * fl.reflection_glare_frac
                or meas.washed_frac > 0.5 * fl.washed_frac or self.window_dev(meas) > 0.3
                or not fl.area_tolerance[0] <= ratio <= fl.area_tolerance[1])  # fmt: skip

    def _fit_rims(self) -> tuple[int, int]:
        """A frame's fit pixels: glare rim and glare zone (work pixels)."""
        f = self.opts.recovery.fit
        return f.glare_rim_px, f.glare_zone_px

    def candidate_pixels(self, src: Callable[..., Callable[[], FitPixels]]
                         ) -> Callable[[], FitPixels]:  # fmt: skip
        """The fit pixels of a frame the glare recovery may fit (``src`` is its
        measurement's ``fit_src``): as the template's frames', plus the last-resort ones
        (``recovery.relaxed.px``)."""
        return src(*self._fit_rims(), self.opts.recovery.relaxed.px)

    def _keep_fit_pixels(self, slot: int, meas: Measurement) -> None:
        """Template learning and calibration from clear frames, whose template fits are
        made as they arrive with ``recovery.refine_every_ok`` (:mod:`._ok_fits`); the
        pixels of frames whose pose may be compromised (glare, a misshapen head window)
        are kept for a template fit at the end."""
        rec, st = self.opts.recovery, self.state
        src, meas.fit_src = meas.fit_src, None  # the frame's buffer is recycled later
        if src is None or meas.touches_frame:
            return
        rims = self._fit_rims()
        if self.maybe_affected(meas):
            if self._fit_allowed(meas):
                meas.fit_px = self.candidate_pixels(src)
                self.spec.candidate(slot, meas)
            return
        self.spec.trusted(slot, meas)
        # clear view (a little glare is masked out of the pixels): every other such
        # frame teaches the template, every other one is kept to measure how well the
        # fit does on clean frames; with refine_every_ok each is fitted as it arrives
        px = None
        if slot % 2 == 0 and len(st.template_frames) < rec.template_frames:
            px = src(*rims)
            st.template_frames.append((slot, meas, px))
            if len(st.template_frames) == rec.template_frames:
                self.fits.submit(self.ok_fits.set_template, list(st.template_frames))
        elif slot % 2 == 1 and len(st.calib) < rec.calib_frames:
            px = src(*rims)
            st.calib.append((slot, meas, px))
        if self.ok_fits.enabled:
            self.fits.submit(self.ok_fits.add, slot, meas, px if px is not None else src(*rims))
        if px is None:
            return
        if (not self.spec.started and len(st.template_frames) == rec.template_frames
                and len(st.calib) == rec.calib_frames):  # fmt: skip
            # both lists are now fixed: the template and the calibration fits are known
            self.spec.start(st.template_frames, st.calib)

    # ---- measuring again --------------------------------------------------------------
    def remeasure_flipped(self, frames: list[tuple[int, np.ndarray]],
                          recs: dict[int, Measurement | None]) -> list[int]:  # fmt: skip
        """Measure ``frames`` again with the opposite head direction; the slots changed."""
        sc = self.scene
        done = []
        prev_u: tuple[float, float] | None = None
        for slot, raw in frames:
            r = recs.get(slot)
            if r is None:
                continue
            pu = (-r.ux, -r.uy) if prev_u is None else prev_u
            roi = expand(r.bbox, max(6.0, 0.05 / sc.geo.mpp), sc.W, sc.H)
            m = self.measure(work_view(raw, sc.bin), roi, r.centroid_px, pu, True)
            if m is not None:
                self._keep_flipped_pixels(m)
                recs[slot] = m
                prev_u = (m.ux, m.uy)
                done.append(slot)
                if slot == self.state.last_slot:
                    self.state.last = m
        return done

    def remeasure_reversed(self, raw: np.ndarray, r: Measurement) -> Measurement | None:
        """Frame ``raw`` measured again around ``r`` with the opposite head direction
        (None: not found, or the heading did not turn round)."""
        sc = self.scene
        roi = expand(r.bbox, max(6.0, 0.05 / sc.geo.mpp), sc.W, sc.H)
        m = self.measure(work_view(raw, sc.bin), roi, r.centroid_px, (-r.ux, -r.uy), True)
        if m is not None and m.ux * r.ux + m.uy * r.uy < 0.0:
            self._keep_flipped_pixels(m)
            return m
        return None

    def _keep_flipped_pixels(self, m: Measurement) -> None:
        """A frame measured again with the head at the other end teaches no template,
        but when its head may be compromised it keeps its pixels for the recovery's fit,
        as while tracking (without them a flagged frame can never be recovered)."""
        src, m.fit_src = m.fit_src, None
        if (src is not None and not m.touches_frame and self.maybe_affected(m)
                and self._fit_allowed(m)):  # fmt: skip
            m.fit_px = self.candidate_pixels(src)

    def _fit_allowed(self, m: Measurement) -> bool:
        """Whether a frame whose head may be compromised is fitted at the end: its head
        ring at most ``recovery.max_glare`` glare or washed out."""
        return max(m.glare_frac, m.washed_frac) <= self.opts.recovery.max_glare

    def bank(self, raw: np.ndarray, meas: Measurement) -> None:
        """Replace the oldest background sample by this frame, the fish's box masked out."""
        sc, ln = self.scene, self.learned
        frame = full_image(work_view(raw, sc.bin))
        frame = frame.copy() if frame is raw else frame
        x0, y0, x1, y1 = meas.bbox
        near = 0.03 / sc.geo.mpp + 2.0
        far = max(self.opts.background.exclusion_margin_m / sc.geo.mpp, near + 1.0)
        boxes = [(x0 - far, y0 - far, x1 + far, y1 + far, 1),
                 (x0 - near, y0 - near, x1 + near, y1 + near, 0)]  # fmt: skip
        k = self.state.bank_next
        ln.sample_ids.discard(id(ln.bg.samples[k]))
        ln.bg.replace_sample(k, frame, boxes)
        self.state.bank_next = (k + 1) % len(ln.bg.samples)


def decoded_slots(path: Path, slots: Collection[int],
                  opts: VisionOptions) -> Iterator[tuple[int, np.ndarray]]:  # fmt: skip
    """Decode the video again with the trial's reader; yield ``(slot, frame)`` for the
    wanted slots in order (each frame is valid until the next step) and stop after the
    last of them.  With PyAV each is decoded from the keyframe before it when that
    saves frames (:mod:`._seek_slots`); the rest, from the start in sequence."""
    last = max(slots)
    done = -1
    if opts.decoder.decoder != "opencv" and pyav_available():
        seeking = seeking_slots(path, sorted(int(s) for s in slots))
        for slot, raw in seeking or ():
            done = slot
            yield slot, raw
    if done >= last:
        return
    stream = open_stream(path, decoder=opts.decoder.decoder, max_frames=last + 1,
                         queue_size=16, decoder_threads=opts.decoder.threads)  # fmt: skip
    try:
        for slot, raw in stream:
            slot = int(slot)
            if slot > done and slot in slots:
                yield slot, raw
            stream.release(raw)
            if slot >= last:
                break
    finally:
        stream.close()


def body_fitter(scene: Scene, opts: VisionOptions) -> BodyFitter | None:
    """The trial's chain fitter from the scene's robot description (None: the body fit
    is off, or the body is a generic one without links)."""
    o = opts.body_fit
    robot = scene.robot if scene.robot is not None else default_robot()
    if not o.enabled or not isinstance(robot, RobotDescription):
        return None
    lengths = [li.length for li in robot.links]
    model = BodyModel.from_outlines(link_outlines(robot), lengths, scene.head_cm,
                                    ramp_m=o.ramp_px * scene.geo.mpp,
                                    rigid=scene.sidecar.ks_gmm_per_deg is None,
                                    joint_zone_m=o.joint_zone_m)  # fmt: skip
    harmonic = (HarmonicStart(scene.fps, cycles=o.harmonic_cycles)
                if o.harmonic_start else None)  # fmt: skip
    return BodyFitter(model, max_iter=o.max_iter, fit_head=o.fit_head,
                      checkerboard_m=scene.geo.mpp if o.checkerboard else None,
                      harmonic=harmonic, harmonic_tol_rad=math.radians(o.harmonic_tol_deg))


def fin_colour(body: BodyFitter | None, scene: Scene, learned: Learned,
               opts: VisionOptions) -> FinColour | None:  # fmt: skip
    """The trial's fin-colour evidence for the body fit (None: off, or no body fit)."""
    if body is None or not opts.body_fit.fin_colour or learned.app is None:
        return None
    return fin_evidence(body.model, scene.geo.mpp, learned.app.settings.shadow_min,
                        opts.body_fit.fin_learn_frames)  # fmt: skip
