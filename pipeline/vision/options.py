"""Options of the tracking stage: :class:`VisionOptions`, one pydantic model in groups.

``python -m pipeline.vision --print-options`` prints the defaults as YAML; ``--options
FILE`` reads any subset of them.  Each field says what it means, its unit and range, and
in one line why it has its value; the measurements behind the tuned values are in
``docs/decisions/vision-*.md`` (one file per decision, named after the option).

Defaults suit 0.5-1 m fish-scale robots filmed from above at 640x512 to 1280x1024.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline.options import OptionGroup, StageOptions


class BackgroundOptions(OptionGroup):
    """Background model: the first seconds' samples, and the frames banked into it."""

    samples: int = Field(15, ge=5, le=200, description=(
        "background sample frames spread over the learning buffer (the median / MAD "
        "of the floor per pixel); 15 is the fewest that keep a moving fish out of it"))
    buffer_s: float = Field(8.0, gt=0.0, le=120.0, description=(
        "seconds of video the background and appearance are learnt from (extended "
        "while the fish rests, up to max_buffer_s); 8 s keeps a resting fish out of "
        "the background on the low-resolution variant (docs/decisions/"
        "vision-background-buffer.md)"))
    max_buffer_s: float = Field(15.0, gt=0.0, le=600.0, description=(
        "longest learning buffer, s: the buffer grows until the fish has swum a body "
        "length plus twice exclusion_margin_m away from where it rested, at most this"))
    bank_every_s: float = Field(1.0, gt=0.0, description=(
        "while tracking, a frame this often (s) replaces the oldest sample, fish masked "
        "out, so the median follows slow light changes"))
    exclusion_margin_m: float = Field(0.12, ge=0.0, le=1.0, description=(
        "margin (m) around the fish masked out of the samples: covers its shadow"))


class SilhouetteOptions(OptionGroup):
    """Foreground test, soft silhouette and head window of every frame."""

    t_any: float = Field(5.0, gt=0.0, description=(
        "foreground threshold in robust floor sigmas, any channel"))
    t_d: float = Field(4.0, gt=0.0, description=(
        "foreground threshold in robust floor sigmas along the learned contrast "
        "direction"))
    a_bin: float = Field(0.5, gt=0.0, lt=1.0, description=(
        "lowest soft-alpha level of the binary silhouette, 0-1 (0.5 = the true outline); "
        "raised per trial above what the deepest shadow reaches"))
    max_shadow: float = Field(0.45, ge=0.0, lt=1.0, description=(
        "deepest shadow expected, as a fraction of the floor's brightness (0-1): sets "
        "the silhouette level and the shadow veto"))
    glare_tau: float = Field(25.0, gt=0.0, description=(
        "brightening of every channel (DN) that marks a pixel as glare"))
    noise_floor: float = Field(2.0, ge=0.0, description=(
        "sensor-noise floor (DN) added to the MAD-based sigmas: a flat floor is not "
        "noise-free"))
    sat_level: float = Field(235.0, gt=0.0, le=255.0, description=(
        "brightness (DN, every channel) of a washed-out, saturated pixel: fish and floor "
        "look alike there"))
    head_cut_m: float = Field(0.14, gt=0.0, description=(
        "head window = the body in front of this distance (m) behind its own centroid: "
        "a rigid part of the head link, unmoved by tail beats"))


class FlagOptions(OptionGroup):
    """Per-frame quality flags (``wall``, ``reflection``) from the silhouette's shape."""

    wall_margin_m: float = Field(0.02, ge=0.0, description=(
        "a silhouette closer than this (m) to a tank wall is flagged wall"))
    reflection_glare_frac: float = Field(0.06, ge=0.0, le=1.0, description=(
        "glare on more than this fraction (0-1) of the head window's outline band: "
        "flagged reflection (with the window's shape half off, or strong glare)"))
    area_tolerance: tuple[float, float] = Field((0.7, 1.4), description=(
        "blob area outside this range times the trial's median area: flagged "
        "reflection (merged with, or cut by, something)"))
    window_area_tolerance: float = Field(0.03, gt=0.0, description=(
        "relative deviation of the head window's area from the trial's median that "
        "flags reflection (the window is rigid: ~1 % scatter on clean frames)"))
    window_width_tolerance: float = Field(0.045, gt=0.0, description=(
        "relative deviation of the head window's lateral spread from the trial's "
        "median that flags reflection"))
    washed_frac: float = Field(0.06, ge=0.0, le=1.0, description=(
        "washed-out fraction (0-1) of the ring around the head window above which the "
        "head may continue under a saturated hotspot: flagged reflection"))
    glare_strong_frac: float = Field(0.15, ge=0.0, le=1.0, description=(
        "glare or washed-out fraction (0-1) of the head window's ring that flags "
        "reflection even when the window's shape looks right"))


class HeadTailOptions(OptionGroup):
    """Heading sign: carried by continuity, checked by body shape and swimming direction."""

    max_gap_s: float = Field(0.5, gt=0.0, description=(
        "the heading's sign is carried across lost frames up to this gap (s); also the "
        "reach of the recovery's motion prediction"))
    flip_split_evidence: float = Field(4.0, ge=0.0, description=(
        "a run of consistent heading is split where its body-shape evidence changes "
        "sign, with at least this much (clipped skew summed, ~0.3 a frame) on each side; "
        "0 = no split (docs/decisions/vision-flip-split-evidence.md)"))


class FitOptions(OptionGroup):
    """Acceptance of one head-template fit as well-determined on its own."""

    cover_min: float = Field(0.6, ge=0.0, le=1.0, description=(
        "a fit is used only when its visible, uncensored pixels carry at least this "
        "fraction (0-1) of the template's outline weight "
        "(docs/decisions/vision-fit-cover-min.md)"))
    low_cover_min: float = Field(0.5, ge=0.0, le=1.0, description=(
        "a fit that saw less than cover_min but at least this much of the outline is "
        "used when it is as clean as a clean frame's (the two factors below)"))
    low_cover_factor: float = Field(1.5, gt=0.0, description=(
        "... its residual at most this times the clean frames' 90th percentile"))
    low_cover_std_factor: float = Field(2.5, gt=0.0, description=(
        "... its position / heading standard deviations at most this times the clean "
        "frames' 90th percentiles (pixels bounded next to glare carry less information)"))
    nose_cover_min: float = Field(0.1, ge=0.0, le=1.0, description=(
        "fraction (0-1) of the nose's outline a fit must see: the nose alone fixes the "
        "position along the axis (docs/decisions/vision-fit-nose-cover-min.md)"))
    resid_factor: float = Field(2.5, gt=0.0, description=(
        "a fit's residual at most this times the 90th percentile of the trial's clean "
        "frames fitted the same way"))
    std_factor: float = Field(5.0, gt=0.0, description=(
        "a fit's position / heading standard deviations at most this times the clean "
        "frames' 90th percentiles: censoring leaves fewer pixels "
        "(docs/decisions/vision-fit-std-factor.md)"))
    glare_rim_px: int = Field(1, ge=0, description=(
        "glare-like and saturated pixels grown by this many work pixels are not "
        "visible to the fit (the glint's blurred rim)"))
    glare_zone_px: int = Field(3, ge=0, description=(
        "within this many work pixels of glare-like pixels a pixel's coverage is only a "
        "bound (glare lightens a dark robot towards the floor); 0 = read as measured "
        "(docs/decisions/vision-fit-glare-zone.md)"))
    censor_outlier: float = Field(0.4, gt=0.0, le=1.0, description=(
        "a pixel the template is certain about whose coverage differs by more than this "
        "(0-1) is an outlier of the censored fit (a glint, a shadow joined to a flank)"))
    censor_rim_px: int = Field(2, ge=0, description=(
        "the censored fit's outliers grown by this many work pixels carry no "
        "information"))


class MotionGateOptions(OptionGroup):
    """A clean fit that is not well-determined, accepted when it agrees with the motion
    of trusted frames on both sides (``motion_gated`` in the summary)."""

    span_s: float = Field(0.14, gt=0.0, description=(
        "the nearest trusted frames before and after are at most this far apart (s; "
        "4 frames at 30 fps): prediction errors grow beyond "
        "(docs/decisions/vision-motion-gate.md)"))
    along_mm: float = Field(2.0, ge=0.0, description=(
        "tolerance (mm) along the predicted heading (99th percentile of trusted frames "
        "against the prediction: 2.0-3.4 mm)"))
    lat_mm: float = Field(1.2, ge=0.0, description="tolerance (mm) across the predicted heading")
    deg: float = Field(1.0, ge=0.0, description="tolerance of the heading, degrees")
    reference_mm: float = Field(5.0, ge=0.0, description=(
        "a trusted frame the prediction leans on that lies further than this (mm) from "
        "the line through its own neighbours does not vouch: gross errors only "
        "(docs/decisions/vision-motion-gate-reference.md)"))
    cover_min: float = Field(0.5, ge=0.0, le=1.0, description=(
        "the fit saw at least this fraction (0-1) of the template's outline"))
    fit_factor: float = Field(1.5, gt=0.0, description=(
        "the fit's residual and standard deviations within this times the "
        "well-determined fits' limits"))


class StretchGateOptions(OptionGroup):
    """Fits further from trusted frames than the motion gate reaches, judged by their
    position along the axis alone (``stretch_gated`` in the summary)."""

    max_s: float = Field(0.5, ge=0.0, description=(
        "longest stretch (s) between trusted frames the gate judges"))
    along_mm: float = Field(5.0, ge=0.0, description=(
        "tolerance (mm) along the fit's axis against the line through the trusted "
        "frames around (3.7-4.8 mm 99th percentile; "
        "docs/decisions/vision-stretch-gate.md)"))
    cover_min: float = Field(0.35, ge=0.0, le=1.0, description=(
        "the fit saw at least this fraction (0-1) of the outline"))


class RelaxedOptions(OptionGroup):
    """Last resort: the frames still flagged refitted with more pixels taken as bounds."""

    px: int = Field(3, ge=0, description=(
        "measured pixels within this many work pixels of foreign or washed-out ones are "
        "bounds in the last-resort fit; 0 = no last resort "
        "(docs/decisions/vision-fit-relaxed.md)"))


class RefindOptions(OptionGroup):
    """Lost frames searched again after tracking."""

    gap_s: float = Field(0.1, ge=0.0, description=(
        "a lost frame whose nearest tracked frames on both sides are within this (s) is "
        "searched again in their boxes"))
    margin_m: float = Field(0.2, ge=0.0, description=(
        "... grown by this margin, m (docs/decisions/vision-refind-lost.md)"))
    backtrack_max_s: float = Field(1.5, ge=0.0, description=(
        "a run of lost frames up to this long (s) that ends at a tracked frame is "
        "tracked again backwards from it; 0 = off (docs/decisions/vision-track-back.md)"))
    relook_max_s: float = Field(5.0, ge=0.0, description=(
        "a run of flagged frames up to this long (s) that ends at an ok frame is measured "
        "again backwards from it, the blob nearest the head taken: a hotspot that cut "
        "the robot in two left the tracker on the rear piece; 0 = off "
        "(docs/decisions/vision-relook-flagged.md)"))
    relook_speed_m_s: float = Field(1.5, gt=0.0, description=(
        "... the walk stops where the head window moves faster than this (m/s: faster "
        "than the robot swims, so another piece of it), and a frame takes the new "
        "measurement only when it lies further than that from its own"))


class RecoveryOptions(OptionGroup):
    """Glare recovery: the trial's rigid head template fitted to compromised frames."""

    refine_ok: bool = Field(True, description=(
        "ok frames touched by glare or a misshapen window take the well-determined "
        "fitted pose too (pose_fit = 2; docs/decisions/vision-fit-refine-ok.md)"))
    refine_every_ok: bool = Field(True, description=(
        "every other ok frame (clear view) takes its well-determined template fit too, "
        "made as the frame arrives (pose_fit = 2): the head window's self-placed cut "
        "doubles the codec's gait-locked edge shifts, the rigid fit does not "
        "(states' Vx 2f line, median of 9 trials 2.76 -> 1.53 mm/s; "
        "docs/decisions/vision-gait-locked-source.md)"))
    refine_every_ok_mm: float = Field(2.0, ge=0.0, description=(
        "... without asking the frame's whole-body chain when the fit lands within this "
        "(mm) of the head window's pose (clean frames: ~0.5 mm apart); further, it takes "
        "the fit unless the chain sides with the window "
        "(docs/decisions/vision-fit-beyond-tol.md)"))
    agree_mm: float = Field(2.0, ge=0.0, description=(
        "the recovery is off for a trial whose clean frames, fitted the same way, land "
        "further than this (median, mm) from their measured poses"))
    max_glare: float = Field(1.0, ge=0.0, le=1.0, description=(
        "frames whose head ring is more than this fraction (0-1) glare or washed out "
        "are not fitted; 1 = every affected frame is, its fit's own tests decide (a "
        "bright floor washes out more than half the ring of a dark head in plain view: "
        "docs/decisions/vision-relook-flagged.md, vision-fit-max-glare.md)"))
    disagree_mm: float = Field(3.0, ge=0.0, description=(
        "an ok frame touched by glare whose fit is not well-determined but lands "
        "further than this (mm) from its measurement is flagged reflection "
        "(docs/decisions/vision-fit-disagree.md)"))
    template_frames: int = Field(80, ge=1, description=(
        "clear frames (every other one) that teach the head template, per trial"))
    calib_frames: int = Field(40, ge=1, description=(
        "clear frames (the others) whose fits calibrate the acceptance limits, per trial"))
    fit: FitOptions = FitOptions()
    motion: MotionGateOptions = MotionGateOptions()
    stretch: StretchGateOptions = StretchGateOptions()
    relaxed: RelaxedOptions = RelaxedOptions()
    refind: RefindOptions = RefindOptions()


class TrajectoryOptions(OptionGroup):
    """Last check: every ok frame against the fish's own motion."""

    along_mm: float = Field(15.0, ge=0.0, description=(
        "an ok frame further than this (mm) along the track from a least-median "
        "quadratic in time through the other ok frames is flagged reflection; 0 = off "
        "(docs/decisions/vision-trajectory-check.md)"))
    window_s: float = Field(1.0, gt=0.0, description=(
        "the quadratic's window, s (the frame at its centre)"))
    max_window_s: float = Field(2.5, gt=0.0, description=(
        "a frame with too few ok neighbours is judged over a window reaching its 8th "
        "neighbour on each side, up to this long (s), the tolerance scaled by it"))


class BodyOptions(OptionGroup):
    """Where the nose sits on the tracked head window (robot geometry).

    The link lengths and the head link's centre of mass come from
    :class:`pipeline.model.params.BodyParams` (the virtual tank's robot); these two are
    the nose offsets used before and instead of the per-trial calibration.
    """

    nose_offset_start_m: float = Field(0.154, gt=0.0, description=(
        "head-window centroid -> nose (m) before the running calibration has samples "
        "(places J1 for the fin-tip search)"))
    nose_offset_fallback_m: float = Field(0.153, gt=0.0, description=(
        "head-window centroid -> nose (m) of the virtual tank's robot, used when a trial "
        "cannot calibrate it (a warning says so)"))


class BodyFitOptions(OptionGroup):
    """The whole-body pose fit: the robot's chain fitted to every tracked frame
    (:mod:`pipeline.vision.body_fit`); it measures the joint angles."""

    enabled: bool = Field(True, description=(
        "fit the chain (head pose and phi1..phi3) to every tracked frame; the tracks "
        "gain phi1..phi3 and their std"))
    ramp_px: float = Field(1.3, gt=0.0, description=(
        "work pixels over which a pixel's coverage rises from 0 to 1 at an edge (one "
        "pixel widened by the optics' blur)"))
    joint_zone_m: float = Field(0.0, ge=0.0, description=(
        "pixels this close (along their link) to a joint are left out (a real outline "
        "bends smoothly round a joint, which no rigid link describes); 0: none, which "
        "fits the tracked videos' joint angles better than 10 mm "
        "(docs/decisions/vision-body-fit-fin-colour.md)"))
    max_iter: int = Field(8, ge=1, description="Levenberg-Marquardt iterations per start")
    checkerboard: bool = Field(True, description=(
        "fit every other work pixel (a checkerboard): half the cost, neighbouring "
        "pixels share the optics' blur"))
    fit_head: bool = Field(True, description=(
        "fit the head pose with the joints (whole chain); False: the head stays where "
        "the head window puts it and the joints are fitted to the tail's pixels"))
    cm_from_chain: bool = Field(False, description=(
        "x0, y0, theta0 of ok frames from the fitted chain instead of the head window "
        "(docs/decisions/vision-body-fit.md has the measured comparison)"))
    fin_colour: bool = Field(True, description=(
        "learn the fin's own colour when it differs from the body's (a black fin on an "
        "orange robot) and add its coverage to the fit's pixels, the floor ring's too "
        "(pipeline.vision.body_evidence; docs/decisions/vision-body-fit-fin-colour.md)"))
    fin_learn_frames: int = Field(30, ge=1, description=(
        "the first fitted frames, from which the fin colour is learned (they are fitted "
        "again once it is known)"))
    harmonic_start: bool = Field(True, description=(
        "start each fit's split phi2 - phi3 from the joints' periodic motion over the "
        "last cycles, and try a fit whose phi1 or fin direction is off that prediction "
        "again from it, keeping the better fit of the pixels (a start only: "
        "pipeline.vision.body_harmonic)"))
    harmonic_cycles: float = Field(2.0, gt=0.0, description=(
        "tail-beat cycles of past fits the periodic prediction is fitted to"))
    harmonic_tol_deg: float = Field(8.0, gt=0.0, description=(
        "a fit whose phi1 or fin direction (phi2 + phi3) is further than this (deg) from "
        "the periodic prediction is tried again from it"))


class DecoderOptions(OptionGroup):
    """How frames are decoded, and the work done while waiting for them (speed only:
    none of these changes the tracks)."""

    decoder: Literal["auto", "pyav", "opencv"] = Field("auto", description=(
        "pyav keeps frames 4:2:0 and converts only the crops looked at; opencv converts "
        "every frame whole; auto = pyav when installed"))
    threads: int | None = Field(None, ge=1, description=(
        "FFmpeg decoder threads (None: one less than the usable cores, so the tracker "
        "has one)"))
    sample_decoder: bool = Field(True, description=(
        "learn from samples a second decoder takes instead of holding the first seconds "
        "decoded (peak memory ~1.3 -> ~0.5 GB at 1280x1024); needs PyAV"))
    queue_frames: int = Field(16, ge=1, description=(
        "decoded frames the reader may hold ahead of the tracker (OpenCV reader: full "
        "BGR frames; more held memory without speed)"))
    reader_queue_mb: float = Field(256.0, gt=0.0, description=(
        "MB of 4:2:0 frames the PyAV reader may decode ahead (130 frames at 1280x1024) "
        "while the background is learnt"))
    process: bool = Field(False, description=(
        "decode in a child process into shared memory instead of a thread (slower: "
        "every frame is copied; docs/decisions/vision-decoder-process.md)"))
    fits_while_tracking: bool = Field(True, description=(
        "run the recovery's early-known template fits while the tracker waits for the "
        "decoder (same tracks, sooner; docs/decisions/vision-fits-while-tracking.md)"))
    fit_thread: bool = Field(True, description=(
        "run the frames' chain and template fits on a thread of their own, in order, "
        "beside the tracking (same tracks, sooner on two cores; "
        "docs/decisions/vision-throughput.md)"))


class WorkOptions(OptionGroup):
    """Which frames, at which resolution."""

    bin_factor: Literal[1, 2] | None = Field(None, description=(
        "2 = work on 2x2-binned images, 1 = full resolution, None = bin when the robot "
        "is at least ~36 px wide (binning keeps the soft mask's moments, 4x less work)"))
    max_frames: int | None = Field(None, ge=1, description=(
        "decode at most this many frames (None: all)"))
    overlay_frames: tuple[int, ...] | None = Field(None, description=(
        "frames whose outline is kept for overlays (None: three spread over the trial)"))


class VisionOptions(StageOptions):
    """All options of the tracking stage (:func:`pipeline.vision.track_video`)."""

    background: BackgroundOptions = BackgroundOptions()
    silhouette: SilhouetteOptions = SilhouetteOptions()
    flags: FlagOptions = FlagOptions()
    head_tail: HeadTailOptions = HeadTailOptions()
    recovery: RecoveryOptions = RecoveryOptions()
    trajectory: TrajectoryOptions = TrajectoryOptions()
    body: BodyOptions = BodyOptions()
    body_fit: BodyFitOptions = BodyFitOptions()
    decoder: DecoderOptions = DecoderOptions()
    work: WorkOptions = WorkOptions()

    def with_changes(self, **groups: dict) -> VisionOptions:
        """A copy with some keys of some groups changed, e.g.
        ``opts.with_changes(recovery={"motion": {"along_mm": 0.0}})`` (validated)."""
        data = self.to_dict()
        for g, changes in groups.items():
            _merge(data.setdefault(g, {}), changes)
        return VisionOptions.from_dict(data, source="options")


def _merge(into: dict, changes: dict) -> None:
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v
