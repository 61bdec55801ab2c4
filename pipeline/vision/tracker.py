"""Markerless tracking of the robot fish in one video: :func:`track_video`.

Pipeline of one video (pure: reads the video and the sidecar, writes nothing)
---------------------------------------------------------------------------
1. decode once, in a child process (:class:`pipeline.vision.video.ProcFrameStream`) or a
   reader thread (:class:`~pipeline.vision.video.AvFrameStream`): frames stay 4:2:0 and
   only the crops looked at are converted to BGR; or OpenCV's
   :class:`~pipeline.vision.video.FrameStream`), counting frames by decoding;
   ``t = frame_index / fps`` with the sidecar's fps if given, else the container's;
2. learn from the first seconds (``buffer_s``; samples from a second decoder, so the
   frames are tracked as they arrive and handed back -- or, with the OpenCV reader,
   the decoded frames held in memory; extended until the fish has swum a body length
   away from where it rested):

   * background: per-pixel median / MAD over ``n_samples`` frames
     (:mod:`pipeline.vision.background`), with the fish masked out of the samples where
     it is found, iteratively (which also finds it where it rested);
   * appearance, learned from the data (no renderer colours): the fish is the elongated
     fish-sized blob that recurs with the same colour difference in the samples; its
     difference to the floor, whitened by the floor's own variability (caustics, drift:
     mostly brightness changes), gives the contrast direction ``d`` -- brightness for a
     dark robot on a light floor, mostly chromaticity for a coloured robot on blue;
3. per frame, as it arrives: region of interest around the predicted position (a global
   search at low resolution when there is no prediction), soft mask and pose
   (:func:`pipeline.vision.pose.measure_frame`); the heading's sign is carried by
   continuity and checked by the body shape at the start of every track segment (a
   correction is re-measured and reported, never silent); now and then a tracked frame
   (fish masked out) replaces the oldest background sample;
4. per trial: the nose offset (window centroid -> nose) calibrated from the pooled
   soft-mask profile, head-link CM = nose - 0.19 m along the head axis, heading made
   continuous, swimming direction vs heading reported, quality flags.

Quality flags (contract): ``ok``; ``lost`` (nothing fish-like: coordinates NaN);
``wall`` (the silhouette touches the tank edge or the frame border); ``reflection``
(the measured pose is not trusted: the blob is much larger/smaller than the fish --
merged with a reflection or a distractor, or partly hidden --; or the head window, a
rigid part of the robot, differs in area or lateral spread from the trial's own
median -- a saturated hotspot hides the nose, a shadow joined one flank --; or glare
covers the head's outline, or the ring around the front of the head is washed out
(saturated in frame and background), with the window's shape also off or much of the
outline affected).  A head window grown by a shadow is first re-measured with a
stricter silhouette level, kept when that restores the rigid head's shape.  Glare over
the fin only leaves the pose ``ok`` but the fin tip NaN.  Flagged frames keep their
(untrusted) coordinates for inspection; the estimation stage does not use them.

Recovery (:mod:`pipeline.vision.template`): a frame flagged ``reflection`` takes the
pose of the trial's rigid head template fitted to it, and becomes ``ok``, when the fit
is well-determined (column ``pose_fit`` = 1; ``fit_*`` columns give every candidate's
fit).  The fit is censored: glare-like and saturated pixels grown by their rim, and
pixels the template is certain about but that contradict it (a glint on the back, a
shadow or floor line joined to a flank) carry no information.  An ``ok`` frame whose
head glare or a misshapen window touched takes the fitted pose too (``pose_fit`` = 2).
A flagged frame whose fit is clean but not well-determined on its own (the nose hidden:
such fits slide along the axis) is recovered when the fitted pose agrees with the motion
of trusted frames on both sides within a few frames (``fit_motion_*`` options); the
pose written is still the fit's, never the prediction.  A lost frame between frames
tracked a few frames away is searched again around them after tracking; the fish found
there is flagged ``reflection`` and recovered only by its own template fit.
Nothing of this runs on a trial without such frames.

Last, every ``ok`` frame is checked against the fish's own motion
(:mod:`pipeline.vision.trajectory`): one lying more than ``trajectory_along_mm`` along
the track from a least-median quadratic in time through the other ``ok`` frames of
the second around it is flagged ``reflection`` (its columns, ``pose_fit`` included,
still say where its pose came from).
"""

from __future__ import annotations

import collections
import math
import os
import sys
import time
from collections.abc import Callable, Collection, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import pandas as pd

from pipeline.camera import CameraModel
from pipeline.contract import (
    QUALITY_LOST,
    QUALITY_OK,
    QUALITY_REFLECTION,
    QUALITY_WALL,
    TRACK_COLUMNS,
    Sidecar,
    check_frame_size,
    load_sidecar,
)
from pipeline.io import PipelineError
from pipeline.model.params import BodyParams
from pipeline.vision._kernels import foreground
from pipeline.vision._speculative import SpeculativeFits, calibration_start, candidate_start
from pipeline.vision.background import BackgroundModel, lowres_view
from pipeline.vision.pose import Appearance, Geometry, Measurement, measure_frame, nose_offset
from pipeline.vision.template import FitPixels, HeadFit, HeadTemplate
from pipeline.vision.trajectory import along_track_residuals
from pipeline.vision.video import (
    AvFrameStream,
    FrameStream,
    ProcFrameStream,
    WindowSampler,
    YuvFrame,
    open_stream,
    pyav_available,
)

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

#: extra columns of the tracks table (after the contract's TRACK_COLUMNS).
EXTRA_COLUMNS: list[str] = [
    "frame", "u0", "v0", "ut", "vt", "area_px", "n_blobs", "contrast", "score", "glare_frac",
    "front_m", "win_width_m", "win_area_m2", "washed_frac", "pose_fit", "fit_x0", "fit_y0",
    "fit_resid", "fit_std_m", "fit_cover",
]  # fmt: skip

Stream = FrameStream | AvFrameStream | ProcFrameStream
_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
#: decoded frames the reader thread may hold ahead of the tracker
_QUEUE = 16
# clear frames that teach the head template and that calibrate its fit, per trial
_TEMPLATE_FRAMES = 80
_CALIB_FRAMES = 40


@dataclass(frozen=True)
class TrackOptions:
    """Tunable settings of :func:`track_video` (defaults suit 0.5-1 m fish-scale robots).

    Attributes
    ----------
    n_samples : background sample frames, spread over the buffered first seconds.
    buffer_s : seconds of video the background and appearance are learnt from
        (extended, up to ``max_buffer_s``, while the fish has not yet swum a body length
        plus twice ``exclusion_margin_m`` away from where it rested): ``n_samples``
        frames spread over it, taken by a second decoder (``sample_decoder``) or from the
        decoded frames held in memory (OpenCV reader: full frames, 3.9 MB each at
        1280x1024).
        6 s instead of 8 s gave the same or better accuracy on 11 default-size trials,
        but on the hard variant (640x512, 25 fps) one trial's background kept the
        resting fish and its first seconds were tracked 2-6 cm off while flagged ok (vx
        RMSE 0.013 -> 0.089 m/s): kept at 8 s.
    max_buffer_s : longest buffer.
    bank_every_s : while tracking, a frame this often replaces the oldest background
        sample (fish masked out), so the median follows slow light changes.
    t_any, t_d : foreground thresholds in robust floor sigmas (any channel / along d).
    a_bin : lowest soft-alpha level of the binary silhouette (0.5 = the true outline);
        raised above what the deepest shadow reaches.
    max_shadow : deepest shadow expected, as a fraction of the floor's brightness.
    glare_tau : brightening of every channel (DN) that marks glare.
    noise_floor : sensor-noise floor added to the MAD-based sigmas, DN.
    head_cut_m : head window = body in front of this distance behind its own centroid.
    wall_margin_m : closer to a tank wall than this: flag ``wall``.
    reflection_glare_frac : glare on more than this fraction of the outline band:
        flag ``reflection`` (see ``glare_strong_frac``).
    area_tolerance : blob area outside this range times the trial's median area: flag
        ``reflection`` (merged with / cut by something).
    window_area_tolerance, window_width_tolerance : the head window is a rigid part of
        the robot: its area or lateral spread differing from the trial's median by more
        than this fraction means the silhouette there is not the robot's (cut by a
        hotspot that hides the nose, grown by a shadow): flag ``reflection``.  On clean
        frames both scatter by ~1 % (0.3-0.5 % robust std).
    washed_frac : more than this fraction of the ring around the head window washed out
        (every channel >= ``sat_level``): the head may continue under a saturated
        hotspot: flag ``reflection``.
    sat_level : brightness (DN, every channel) of a washed-out, saturated pixel.
    glare_strong_frac : glare or washed-out pixels on more than this fraction of the head
        window's outline (ring): flag ``reflection`` even when the window's shape looks
        right (below it, only when the shape is also half-way off its tolerance).
    max_gap_s : the heading's sign is carried across lost frames up to this gap.
    flip_split_evidence : a run of consistent heading (see :func:`_head_tail_runs`) is
        split where its body-shape evidence changes sign, when it holds a stretch of
        each sign carrying at least this much of it (clipped skew summed over
        well-measured frames, ~0.3 a frame: ~0.5 s of frames at 30 fps; see
        :func:`_shape_splits`); each part then takes its own sign.  A heading that
        turns by 180 deg a little at a time through a bad stretch (a glare passage) was
        carried tail-first through the rest of the trial: on an unseen virtual tank (seed
        1), JN1_w28_xi70 was tracked tail-first for its last 150 frames.  0 = no split.
    exclusion_margin_m : margin around the fish masked out of background samples
        (covers its shadow).
    fit_cover_min : a compromised frame's head-template fit is used only when the
        visible, uncensored pixels carry at least this fraction of the template's outline
        weight.  With the censored fit (below) 0.6: on 8 glare / shadow trials of the
        virtual tank, fits that kept more than 60 % of the outline (and the nose, below)
        were within 3.4 mm of the truth (0.7 mm rms), the failures all had less.
    fit_low_cover_min, fit_low_cover_factor, fit_low_cover_std_factor : a fit that saw
        less than ``fit_cover_min`` but at least ``fit_low_cover_min`` of the outline is
        used only when it is as clean as a clean frame's: residual at most
        ``fit_low_cover_factor`` and standard deviations at most
        ``fit_low_cover_std_factor`` times the clean frames' 90th percentiles (heads
        along a floor line, 50-60 % of the outline seen, fitted to 0.2-1 mm; the wrong
        fits of heads next to a hotspot had 1.7-2.2 times the clean residual; the
        pixels bounded next to glare carry less information, so good fits' standard
        deviations are larger: JN3_w18_xi70 467-472, 0.1-2.7 mm off, reached 1.6-2.2
        times the clean ones).
    fit_nose_cover_min : ... and at least this fraction of the nose's outline (the front
        ``nose_band_m`` of the template) seen.  It was 0.5 while a nose under faint glare
        was read as floor (the fits slid back); with those pixels bounded
        (``fit_glare_zone_px``) the fits of the default set's candidates that saw 0.1-0.5
        of the nose and passed the other tests were within 2.1 mm of the truth (after the
        trial's own bias), so only a nose seen hardly at all is refused.
    fit_agree_mm : the recovery is off for a trial whose clean frames, fitted the same
        way, land further than this (median, mm) from their measured poses.
    fit_max_glare : frames whose head window's outline ring is covered by glare or
        washed out beyond this fraction are not fitted (half the head gone: not worth
        the pixels' memory); below it the censored fit takes them and its own tests
        decide.  The uncensored fit was biased by glare (2-28 mm off while its
        covariance claimed 0.2-0.4 mm: the hotspot's unsaturated rim biases the soft
        mask), so this was 0.005; censored fits of heads with up to 23 % of the ring
        washed out were within 2 mm.
    fit_resid_factor, fit_std_factor : ... and when its residual and its position /
        heading standard deviations are at most these multiples of the 90th percentile
        of the same figures on this trial's clean frames fitted the same way.  Censoring
        leaves fewer pixels, so a good fit's standard deviation is larger than a clean
        one's: it was 2 without censoring (good censored fits reached 2.5x), 3 with it,
        and is 5 with the bounded pixels next to glare (JN3_w22_xi10 455-461, 0.9-1.8 mm
        off, had 3.3-3.9 times the clean figure; on the default set no fit more than
        5 mm off was accepted by the larger factor).
    fit_glare_rim_px : glare-like and saturated pixels grown by this many work pixels
        are not visible to the fit (the glint's blurred rim).
    fit_glare_zone_px : within this many work pixels of glare-like pixels a pixel's
        coverage is only a bound for the fit (glare lightens a dark robot towards the
        floor; see :func:`~pipeline.vision.pose.glare_bound_sign`); 0 = such pixels are
        read as measured.  On the default set this took the flagged frames from 51 to
        23 with the acceptance below (ok-frame position RMSE 1.663 -> 1.661 mm; hard
        variant 94 -> 82 flagged, 2.411 -> 2.410 mm).  Not next to washed-out pixels:
        there a floor pixel just short of saturation is floor, and bounded it let the
        nose slide forward (JN3_w18_xi10 366-372 3-4.5 mm off, 0.2-1 mm read as
        measured).
    fit_censor_outlier, fit_censor_rim_px : the censored fit
        (:meth:`~pipeline.vision.template.HeadTemplate.fit_censored`): a pixel the
        template is certain about whose coverage differs by more than
        ``fit_censor_outlier`` is an outlier (a glint on the back, a shadow or floor line
        joined to a flank), and the outliers grown by ``fit_censor_rim_px`` carry no
        information.
    fit_disagree_mm : such a frame (``ok``, touched by glare) whose fit is not
        well-determined but lands further than this from its measured pose is flagged
        ``reflection``: its measurement is contradicted.  On the default 48 trials, the
        10 such frames were 4.6-15 mm off (median 8.7 mm; the other touched frames'
        median 2.4 mm).
    fit_stretch_max_s, fit_stretch_along_mm, fit_stretch_cover_min : flagged frames
        further from trusted frames than the motion gate reaches, up to
        ``fit_stretch_max_s`` between trusted frames, whose fit saw at least
        ``fit_stretch_cover_min`` of the outline and is as clean as the motion gate asks:
        recovered when the position along the fit's axis is within
        ``fit_stretch_along_mm`` of the motion of the trusted frames around
        (:func:`_stretch_gate`).  On the default set: 23 -> 5 flagged frames, the 18
        recovered 0.2-3.6 mm off the truth; hard variant 82 -> 78.
    fit_relaxed_px : the frames still flagged after both gates are refitted as a last
        resort with more pixels taken as bounds (of a robot with a bound sign): the
        fish-like pixels off the blob (a nose cut off by a floor line under glare), then
        also the measured pixels within this many work pixels of them (the lightened
        nose's rim), then also those next to washed-out pixels
        (:meth:`~pipeline.vision.template.FitPixels.relax`), the less relaxed first;
        a fit is accepted by the motion or the stretch gate on the same terms as above
        (summary key ``relaxed_gated``).  0 = no last resort.  On the default set:
        5 -> 1 flagged frames, the 4 recovered 1.2-2.5 mm off the truth (fits of the
        same frames that slid 13-70 mm before); hard variant 78 -> 76 (1.3, 1.6 mm).
        No other frame changed.
    fit_refine_ok : frames left ``ok`` although glare, a washed-out ring or a misshapen
        window touched the head take the fitted pose too when the fit is well-determined
        (tracks column ``pose_fit`` = 2; recovered flagged frames are 1).  On the
        default 48 trials: 2295 such frames, 2.36 mm rms off as measured, 1.85 mm
        fitted (worse by 5-10 % on 2 trials whose every frame is ~2.3 mm off).
    fit_motion_span_s, fit_motion_along_mm, fit_motion_lat_mm, fit_motion_deg : a
        ``reflection`` frame whose fit is not well-determined (mostly: the nose hidden
        next to a washed-out hotspot or a dark floor line, ``cover_nose`` too low) is
        recovered (``pose_fit`` = 1) when its fitted pose agrees with the motion of
        trusted frames (unaffected ``ok`` frames, well-determined fits) on both sides,
        the nearest two at most ``fit_motion_span_s`` apart (4 frames at 30 fps): along
        the predicted heading within ``fit_motion_along_mm``, across it within
        ``fit_motion_lat_mm``, heading within ``fit_motion_deg`` (:func:`_motion_gate`;
        the prediction gates, the pose written is the fit's).  Such fits were off
        0.3-63 mm, nearly all of it along the axis (across < 1 mm, heading < 1 deg but
        in the worst).  Measured on 10 default trials, trusted poses against the
        prediction from the others (nearest before / after b / a frames away): along
        0.68, 0.80, 0.94, 1.03 mm rms (99th percentiles 2.3, 2.7, 3.1, 3.4 mm) for
        b / a = 1 / 1, 1 / 2, 1 / 3, 2 / 2, but 1.23 and 1.51 mm (4.0, 4.9 mm) for 2 / 3
        and 3 / 3, hence the span; across 0.18-0.35 mm rms (99th percentiles
        0.6-1.1 mm); heading 99th percentiles 0.5-0.7 deg.  97 % of the well-determined
        fits pass these tolerances.  On the 8 default trials with such frames, 15 of
        the remaining fits had such a prediction: the 10 accepted (|along| <= 1.92,
        |across| <= 1.04 mm) are 0.5-3.3 mm off the truth (1.85 mm rms; the 3.3 mm one
        in a trial whose ok frames are 2.3 mm rms); rejected were 2.1-3.2 mm along (fits
        2.7-3.7 mm off, one 0.9 mm) and one 1.5 mm across (3.3 mm off).  (These figures
        are for the quadratic prediction along the axis too; since the line, see
        :func:`_predict_motion`, 96.9 % of the trusted frames of four folders pass the
        along and across tolerances with their neighbours 1-3 frames away, 93.3 % of
        those touched by glare; 96.4 and 91.9 % with the quadratic.)
    fit_motion_reference_mm : ... and when neither of the two trusted frames that
        prediction leans on (the nearest before, the nearest after) lies further than
        this along its heading from the line between the other one and its own next
        trusted neighbour (:func:`_doubtful_reference`).  Why: a fit taken as
        well-determined can be off by centimetres (seed-3 tank JN1_w20_xi70 405, 17 mm)
        and the line through it accepted fits 6-11 mm off.  Such a line spans twice the
        gap, where trusted frames lie up to ~3.3 mm from it (99th percentile), so the
        tolerance catches gross errors only; 5 mm, as ``fit_stretch_along_mm``.
    fit_motion_cover_min, fit_motion_fit_factor : ... and when that fit saw at least
        ``fit_motion_cover_min`` of the template's outline and its residual and standard
        deviations are within ``fit_motion_fit_factor`` times the well-determined fits'
        limits (three accepted fits had 1.02-1.2 times a limit; the outline seen was
        0.55-0.99).
    backtrack_max_s : a run of lost frames (at most this long) that ends at a tracked
        frame is tracked again backwards from it (:func:`_track_back`), frame by frame
        until the fish is not found; what it finds is flagged ``reflection`` until its
        head-template fit recovers it.  Why: the forward pass loses the fish while it
        passes under a blown-out glare patch and picks it up only once the blob is whole
        again, though its head came out in front of the patch frames earlier (unseen
        tank, seed 1: 4 runs of 14-35 lost frames).  0 = off.
    refind_gap_s, refind_margin_m : a lost frame whose nearest tracked frames on both
        sides are within ``refind_gap_s`` is searched again after tracking
        (:func:`_refind_lost`), in their boxes grown by ``refind_margin_m``; what it finds
        is flagged ``reflection`` until its head-template fit recovers it.  The one lost
        frame of the default 48 trials (tracked neighbours 2 and 1 frames away; its blob
        kept touching the region's edge) was found with the stricter silhouette in a
        region grown by 0.2 m (45 px; 10 px were not enough, 40 px were) and recovered
        0.4 mm off the truth.
    trajectory_along_mm, trajectory_window_s : last, an ``ok`` frame whose head-link
        position lies more than ``trajectory_along_mm`` along the track from a robust
        (least-median) quadratic in time through the other ``ok`` frames within
        ``trajectory_window_s`` is flagged ``reflection`` (:mod:`.trajectory`; listed in
        the summary's ``trajectory_outliers_mm``).  Why: with the whole head under a
        blown-out patch for longer than ``max_gap_s`` the template fitted the visible
        rear body's end as a nose, well-determined by every per-frame test, and no
        trusted frame was near enough to contradict it (seed-2 tank, JN1_w28_xi70
        273-285: ``ok`` 150-263 mm behind the truth).  On the truth a quadratic over
        +-1 s predicts the position along the track to 6.5 mm at most; good ``ok`` frames
        (within 1 cm of the truth) of the default, seed-1, seed-2 and hard sets were
        7.3, 8.3, 9.9 and 9.1 mm at most from it.  Lateral positions are not tested (the
        head sways up to 15 mm from such a quadratic).  0 = off.
    trajectory_max_window_s : a frame with too few ``ok`` neighbours within
        ``trajectory_window_s`` (a gap next to it) is judged over a window reaching its
        8th ``ok`` neighbour on each side, up to this long, with the tolerance scaled by
        the window (seed-4 tank, JN1_w20_xi10 148-150: a head fitted at a patch's edge
        200 mm behind the truth, in the middle of a 2 s passage, had too few neighbours
        within 1 s to be judged).
    overlay_frames : frame indices whose outline is kept for :meth:`TrackResult.overlay`
        (None: three frames spread over the trial).
    max_frames : decode at most this many frames (None: all).
    bin_factor : work on 2x2-binned images (2) or at full resolution (1); None: bin when
        the fish is at least ~36 px wide (box binning keeps the soft mask's moments, and
        it makes the per-frame work 4x smaller).
    decoder_threads : FFmpeg decoder threads (None: one less than the usable cores, so
        that the tracker, which runs in parallel with the decoder, has a core).
    decoder : ``"pyav"`` (frames stay 4:2:0 and only the crops the tracker looks at are
        converted to BGR: :class:`~pipeline.vision.video.AvFrameStream`), ``"opencv"``
        (``cv2.VideoCapture``, every frame converted whole) or ``"auto"`` (PyAV when
        installed).
    sample_decoder : learn the background from samples that a second decoder takes
        from the first ``buffer_s`` seconds (:class:`~pipeline.vision.video.WindowSampler`)
        instead of holding those seconds of decoded frames: the frames are tracked as
        they arrive and handed back (peak memory ~1.3 GB -> ~0.5 GB at 1280x1024).
        Needs the PyAV decoder.  (Keyframes decoded alone were tried: intra-coded
        frames differ from the tracked ones, vx RMSE +30-40 % on the hard variant.)
    reader_queue_mb : decoded 4:2:0 frames the PyAV reader may hold ahead of the
        tracker, in MB (130 frames at 1280x1024): it decodes ahead while the background
        is learnt, instead of idling on a full queue.
    decoder_process : the PyAV reader decodes in a child process into shared memory
        (:class:`~pipeline.vision.video.ProcFrameStream`) instead of a thread.  Off by
        default: the thread hands the decoder's own planes to the tracker, while the
        process copies every frame into the ring (0.25-0.8 ms a frame at 1280x1024);
        throughput ratio 0.78 / 0.72 / 0.81 (thread) against 0.69 / 0.67 / 0.73
        (process) on three default trials, measured.
    fits_while_tracking : the glare recovery's template fits whose inputs are known
        before the end (the calibration frames; candidates from their own pose and
        their first motion prediction) are computed while the tracker waits for the
        decoder (:mod:`~pipeline.vision._speculative`), and reused when their inputs
        turn out identical: the same tracks, sooner (post-processing 0.18 -> 0.08 s and
        0.34 -> 0.21 s on two default trials, measured).  False: all after tracking.
    """

    n_samples: int = 15
    buffer_s: float = 8.0
    max_buffer_s: float = 15.0
    bank_every_s: float = 1.0
    t_any: float = 5.0
    t_d: float = 4.0
    a_bin: float = 0.5
    max_shadow: float = 0.45
    glare_tau: float = 25.0
    noise_floor: float = 2.0
    head_cut_m: float = 0.14
    wall_margin_m: float = 0.02
    reflection_glare_frac: float = 0.06
    area_tolerance: tuple[float, float] = (0.7, 1.4)
    window_area_tolerance: float = 0.03
    window_width_tolerance: float = 0.045
    washed_frac: float = 0.06
    glare_strong_frac: float = 0.15
    sat_level: float = 235.0
    max_gap_s: float = 0.5
    flip_split_evidence: float = 4.0
    exclusion_margin_m: float = 0.12
    fit_cover_min: float = 0.6
    fit_low_cover_min: float = 0.5
    fit_low_cover_factor: float = 1.5
    fit_low_cover_std_factor: float = 2.5
    fit_nose_cover_min: float = 0.1
    fit_agree_mm: float = 2.0
    fit_max_glare: float = 0.5
    fit_resid_factor: float = 2.5
    fit_std_factor: float = 5.0
    fit_glare_rim_px: int = 1
    fit_glare_zone_px: int = 3
    fit_censor_outlier: float = 0.4
    fit_censor_rim_px: int = 2
    fit_refine_ok: bool = True
    fit_disagree_mm: float = 3.0
    fit_motion_span_s: float = 0.14
    fit_motion_along_mm: float = 2.0
    fit_motion_lat_mm: float = 1.2
    fit_motion_deg: float = 1.0
    fit_motion_reference_mm: float = 5.0
    fit_motion_cover_min: float = 0.5
    fit_motion_fit_factor: float = 1.5
    fit_stretch_max_s: float = 0.5
    fit_stretch_along_mm: float = 5.0
    fit_stretch_cover_min: float = 0.35
    fit_relaxed_px: int = 3
    refind_gap_s: float = 0.1
    refind_margin_m: float = 0.2
    backtrack_max_s: float = 1.5
    trajectory_along_mm: float = 15.0
    trajectory_window_s: float = 1.0
    trajectory_max_window_s: float = 2.5
    overlay_frames: tuple[int, ...] | None = None
    max_frames: int | None = None
    bin_factor: int | None = None
    decoder_threads: int | None = None
    decoder: str = "auto"
    sample_decoder: bool = True
    reader_queue_mb: float = 256.0
    decoder_process: bool = False
    fits_while_tracking: bool = True


@dataclass
class TrackResult:
    """Tracks of one video and what happened while making them.

    Attributes
    ----------
    tracks : DataFrame
        one row per frame: the contract's ``t, x0, y0, theta0, xt, yt, quality`` and
        :data:`EXTRA_COLUMNS` (frame index, pixel positions, blob area, blob count,
        contrast in floor sigmas, head-tail shape score, glare fraction).
    summary : dict
        JSON-ready: frames, lost count, fps used, warnings, learned appearance, timing.
    overlays : dict
        frame index -> outline / CM / fin tip / head axis in frame pixels.
    """

    tracks: pd.DataFrame
    summary: dict[str, Any]
    overlays: dict[int, dict[str, Any]] = field(default_factory=dict)

    def to_pandas(self) -> pd.DataFrame:
        """The tracks table (a copy)."""
        return self.tracks.copy()

    def plot(self) -> Figure:
        """Figure: trajectory in the tank coloured by quality flag, and heading vs time."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        df = self.tracks
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 8), height_ratios=[3, 2])
        colours = {QUALITY_OK: "tab:blue", QUALITY_WALL: "tab:orange",
                   QUALITY_REFLECTION: "tab:red"}  # fmt: skip
        ax1.plot(df.xt, df.yt, color="0.7", lw=0.8, label="fin tip")
        for q, c in colours.items():
            m = df.quality == q
            if m.any():
                ax1.scatter(df.x0[m], df.y0[m], s=4, color=c, label=f"CM ({q})")
        L, W = self.summary.get("tank_size_m", [5.0, 4.0])
        ax1.add_patch(plt.Rectangle((0, 0), L, W, fill=False, color="k", lw=1))
        ax1.set_aspect("equal")
        ax1.set_xlabel("x (m)")
        ax1.set_ylabel("y (m)")
        ax1.set_title(f"{self.summary.get('trial_id', '')}: head-link CM and fin tip")
        ax1.legend(loc="upper right", fontsize=8)
        ax2.plot(df.t, np.degrees(df.theta0), color="tab:blue", lw=1)
        lost = (df.quality == QUALITY_LOST).to_numpy()
        if lost.any():
            ymin, ymax = ax2.get_ylim()
            ax2.fill_between(df.t, ymin, ymax, where=lost, color="0.6", alpha=0.4, step="mid",
                             label="lost")  # fmt: skip
            ax2.set_ylim(ymin, ymax)
        for q in (QUALITY_WALL, QUALITY_REFLECTION):
            m = df.quality == q
            if m.any():
                ax2.scatter(df.t[m], np.degrees(df.theta0[m]), s=8, color=colours[q], label=q)
        ax2.set_xlabel("t (s)")
        ax2.set_ylabel("theta0 (deg)")
        if ax2.get_legend_handles_labels()[0]:
            ax2.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        return fig

    def overlay(self, frame: np.ndarray, index: int) -> np.ndarray:
        """Draw frame ``index``'s outline, head axis, CM and fin tip on a copy of ``frame``."""
        from pipeline.vision.overlay import draw_overlay

        return draw_overlay(frame, self.overlays.get(index))


# ======================================================================================
# helpers
# ======================================================================================


@dataclass
class _Candidate:
    centroid: tuple[float, float]  # frame px (stored resolution)
    bbox: tuple[int, int, int, int]
    area_px: float
    elong: float
    delta: np.ndarray
    mask: np.ndarray | None = None  # low-resolution component mask (uint8) ...
    mask_origin: tuple[int, int] = (0, 0)  # ... and its top-left corner, low-res px


class _Binned:
    """A stored frame seen through ``b`` x ``b`` box binning, computed per crop.

    ``view[y0:y1, x0:x1]`` bins only that region (the tracker's ROI), so binning costs
    nothing for the rest of the frame; :meth:`full` bins the whole frame (global search).
    """

    __slots__ = ("f", "b", "shape", "_full")

    def __init__(self, frame: np.ndarray, b: int) -> None:
        self.f = frame
        self.b = b
        self.shape = (frame.shape[0] // b, frame.shape[1] // b, 3)
        self._full: np.ndarray | None = None

    def __getitem__(self, key: tuple[slice, slice]) -> np.ndarray:
        ys, xs = key
        b = self.b
        y0, y1 = ys.start or 0, self.shape[0] if ys.stop is None else ys.stop
        x0, x1 = xs.start or 0, self.shape[1] if xs.stop is None else xs.stop
        sub = self.f[y0 * b : y1 * b, x0 * b : x1 * b]
        return cv2.resize(sub, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)

    def full(self) -> np.ndarray:
        if self._full is None:
            self._full = self[0 : self.shape[0], 0 : self.shape[1]]
        return self._full


def _work(frame: np.ndarray, b: int) -> np.ndarray | _Binned:
    return frame if b == 1 else _Binned(frame, b)


def _full(view: np.ndarray | _Binned | YuvFrame) -> np.ndarray:
    return view.full() if isinstance(view, _Binned | YuvFrame) else view


def _world_maps(cam: CameraModel, W: int, H: int,
                scale: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """World (x, y) of every work pixel centre and each pixel's world area (m^2).

    The lens + homography + depth mapping is smooth: bilinear interpolation of an 8-px
    grid is exact to ~1e-3 px, and 60x cheaper than mapping every pixel.  The area is
    ``|det d(x, y) / d(u, v)|`` from the grid's finite differences.
    """
    g = 8
    gu = np.arange(0, W + g, g, dtype=float)
    gv = np.arange(0, H + g, g, dtype=float)
    uu, vv = np.meshgrid(gu, gv)
    # work pixel -> original pixel (centres): u = (u_s + 0.5) * scale - 0.5
    raw = np.stack([(uu + 0.5) * scale - 0.5, (vv + 0.5) * scale - 0.5], axis=-1)
    w = cam.pixel_to_world(raw)
    xu, xv = np.gradient(w[..., 0], g, axis=1), np.gradient(w[..., 0], g, axis=0)
    yu, yv = np.gradient(w[..., 1], g, axis=1), np.gradient(w[..., 1], g, axis=0)
    area = np.abs(xu * yv - xv * yu)
    mx, my = np.meshgrid(np.arange(W, dtype=np.float32) / g, np.arange(H, dtype=np.float32) / g)
    X = cv2.remap(w[..., 0].astype(np.float32), mx, my, cv2.INTER_LINEAR)
    Y = cv2.remap(w[..., 1].astype(np.float32), mx, my, cv2.INTER_LINEAR)
    A = cv2.remap(area.astype(np.float32), mx, my, cv2.INTER_LINEAR)
    return X, Y, A


def _kernel_params(opts: TrackOptions, *, shadow_min: float = 0.45, glare_on: bool = True,
                   den_min: float = 5.0, a_bin: float | None = None,
                   veto_dark: bool = False) -> np.ndarray:  # fmt: skip
    a_bin = opts.a_bin if a_bin is None else a_bin
    return np.array(
        [opts.noise_floor, opts.noise_floor, opts.t_any, opts.t_d, a_bin, shadow_min, 0.04,
         opts.glare_tau, 1.0 if glare_on else 0.0, den_min, 1.0 if veto_dark else 0.0],
        dtype=np.float64,
    )  # fmt: skip


def _coarse_candidates(
    frame: np.ndarray, lo: BackgroundModel, step: int, app: Appearance, nominal_px: float,
    *, spatial: bool = False,
) -> list[_Candidate]:
    """Fish-sized blobs of a whole frame at low resolution (every ``step``-th pixel).

    With ``spatial`` the background is the frame itself, median-filtered over ~3 fish
    widths (which removes the fish but keeps the floor's coarse pattern), and the noise
    a global robust scale: the fallback for a fish that hardly moves, which a temporal
    median cannot separate from the floor.
    """
    view = lowres_view(_full(frame), step)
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
    out: list[_Candidate] = []
    s2 = step * step
    o = step // 2
    for k in range(1, n):
        area = stats[k, cv2.CC_STAT_AREA] * s2
        if area < 0.25 * nominal_px or area > 4.0 * nominal_px:
            continue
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
        out.append(
            _Candidate(
                centroid=(cx * step + o, cy * step + o),
                bbox=(x * step + o - step, y * step + o - step,
                      (x + bw) * step + o + step, (y + bh) * step + o + step),  # fmt: skip
                area_px=float(area),
                elong=elong,
                delta=delta.astype(np.float64),
                mask=sub.astype(np.uint8),
                mask_origin=(x, y),
            )
        )
    return out


def _feature_distance(c: _Candidate, delta: np.ndarray, area: float,
                      elong: float | None = None) -> float:  # fmt: skip
    """Dissimilarity of a candidate to the fish: colour difference, area, elongation."""
    f = (np.linalg.norm(c.delta - delta) / max(np.linalg.norm(delta), 1.0)
         + abs(math.log(max(c.area_px, 1.0) / max(area, 1.0))))  # fmt: skip
    if elong is not None:
        f += abs(math.log(max(c.elong, 1.0) / max(elong, 1.0)))
    return float(f)


def _expand(bbox: tuple[int, int, int, int], margin: float, W: int, H: int,
            shift: tuple[float, float] = (0.0, 0.0)) -> tuple[int, int, int, int]:  # fmt: skip
    x0, y0, x1, y1 = bbox
    dx, dy = shift
    m = int(math.ceil(margin))
    return (
        max(0, int(math.floor(x0 + min(dx, 0))) - m),
        max(0, int(math.floor(y0 + min(dy, 0))) - m),
        min(W, int(math.ceil(x1 + max(dx, 0))) + m),
        min(H, int(math.ceil(y1 + max(dy, 0))) + m),
    )


# ======================================================================================
# the stage
# ======================================================================================


class _Tracker:
    """State of one :func:`track_video` call (kept together for the re-measure pass)."""

    def __init__(self, width: int, height: int, fps: float, sidecar: Sidecar,
                 opts: TrackOptions, name: str) -> None:  # fmt: skip
        self.sidecar = sidecar
        self.opts = opts
        self.name = name
        self.fps = fps
        self.warnings: list[str] = []
        self.cam = CameraModel.from_sidecar(sidecar)
        mpp_stored = self.cam.metres_per_pixel()
        if opts.bin_factor is None:
            # bin when the robot is >= ~36 px wide: 18 px binned still resolve its outline to
            # ~0.1 px; at 1280x1024 (23 px) full resolution is needed for 2 mm
            self.bin = 2 if 0.1 / mpp_stored >= 36 else 1
        else:
            self.bin = max(1, int(opts.bin_factor))
        self.scale = self.bin  # original px per work px
        self.H, self.W = height // self.bin, width // self.bin
        body = BodyParams()
        geo_l = body.arrays()["length"]
        self.body_length = float(body.body_length)
        self.head_length = float(geo_l[0])
        self.head_cm = float(body.arrays()["lc"][0])
        mpp = self.cam.metres_per_pixel() * self.scale
        self.geo = Geometry(mpp=mpp, head_cut_m=opts.head_cut_m,
                            tank_size_m=(sidecar.tank_length_m, sidecar.tank_width_m),
                            head_length_m=float(geo_l[0]), mid_length_m=float(geo_l[1] + geo_l[2]),
                            fin_length_m=float(geo_l[3]))  # fmt: skip
        self.nose_est = 0.154  # head-window centroid -> nose, refined while tracking
        # silhouette ~ body length x mean width 0.07 (+ fin): only sets search windows
        self.nominal_px = 0.13 * self.body_length**2 / mpp**2
        width_px = 0.1 * self.body_length / 0.55 / mpp
        self.step = max(1, int(width_px / 4.5))
        self.X, self.Y, self.area = _world_maps(self.cam, self.W, self.H, self.scale)

    # ---- background and appearance ------------------------------------------------------
    def learn(self, frames: list[np.ndarray]) -> None:
        """Background model and fish appearance from the buffered first frames."""
        opts = self.opts
        n = len(frames)
        ns = max(5, min(opts.n_samples, n))
        idx = np.unique(np.linspace(0, n - 1, ns).round().astype(int))
        self.sample_idx = idx
        samples = [_full(_work(frames[i], self.bin)) for i in idx]
        bg = BackgroundModel(samples, tile=16)
        self.bg = bg
        generic = Appearance(d=np.zeros(3), fish=np.zeros(3), delta=np.zeros(3),
                             params=_kernel_params(opts), area_m2=float("nan"))  # fmt: skip
        # Iterative fish exclusion.  The plain median contains the fish wherever it rested
        # in most samples (a trial starts from rest; short clips).  Once the fish is found
        # in some samples, the background is re-estimated from those samples only, each
        # with the fish masked out: there the floor is visible where the fish rested in
        # the other samples, so the fish is found in them too.  Repeat until no new sample
        # is found; finally every sample contributes, each with its fish masked out.
        lo = bg.lowres(self.step)
        lo.compute_all()
        chosen: list[_Candidate | None] = [None] * len(samples)
        for _round in range(8):
            found = self._find_in_samples(samples, lo, generic, near=chosen)
            spatial = _round == 0 and sum(c is not None for c in found) < 2
            if spatial:
                # the fish hardly moved: find it against the frames' own spatial median
                found = self._find_in_samples(samples, lo, generic, spatial=True)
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
            self._set_exclusions(chosen, only_found=True)
            lo.compute_all()
            if not new and _round > 0:
                break
        self._set_exclusions(chosen, only_found=False)
        lo.compute_all()
        if sum(c is not None for c in chosen) < 2:
            self.found = False
            self.buffer_travel_m = 0.0
            return
        self.found = True
        self.app = self._appearance(samples, lo, chosen)
        self.elong_ref = float(np.median([c.elong for c in chosen if c is not None]))
        # the fish's area as seen in the samples: anchors the running reference area
        # (the first tracked frames may all be cut by glare or merged with it)
        self.learn_area = float(np.median([c.area_px for c in chosen if c is not None]))
        bg.set_direction(self.app.d)
        lo.set_direction(self.app.d)
        lo.compute_all()
        self.lo = lo
        self.n_sample_fish = sum(c is not None for c in chosen)
        found = [c for c in chosen if c is not None]
        # how far the fish got during the buffer: the background where it rested is
        # only reliable once it has left (checked by the caller)
        pts = np.array([c.centroid for c in found])
        self.buffer_travel_m = float(np.max(np.hypot(*(pts - pts[0]).T))) * self.geo.mpp
        self.sample_ids = {id(sm) for sm in bg.samples}
        self.ref_area = None
        self._areas: list[float] = []
        # running reference of the head window's (area, lateral std), from frames in
        # clear view (no glare, nothing washed out next to the head)
        self.win_ref: tuple[tuple[float, float], tuple[float, float]] | None = None
        self._win: list[tuple[float, float]] = []
        self._strict: Appearance | None = None
        self._pool: list[Measurement] = []
        self.last: Measurement | None = None
        self.last_slot = -(10**9)
        self._vel = (0.0, 0.0)
        self._vel_w = (0.0, 0.0)
        self._bank_next = 0  # oldest sample: replaced next by a tracked frame
        self._seg_start = -1
        self.events: list[str] = []
        # clear frames that teach the rigid head template and calibrate its fit; kept as
        # (slot, measurement, pixels thunk) and used at the end only if the frame's
        # measurement still stands (a head-tail correction replaces it)
        self.template_frames: list[tuple[int, Measurement, Callable[[], FitPixels]]] = []
        self.calib: list[tuple[int, Measurement, Callable[[], FitPixels]]] = []
        # the recovery's fits whose inputs are known early, run while the decoder is
        # behind (see :mod:`._speculative`)
        max_gap = _max_gap(self.opts, self.fps)
        self.spec = SpeculativeFits(
            self.geo.mpp, _censored_fit(opts), horizon=max_gap + 1,
            predict=lambda trusted, keys, i: _predict(trusted, keys, i, max_gap),
            enabled=self.opts.fits_while_tracking)  # fmt: skip

    def _set_exclusions(self, chosen: list[_Candidate | None], *, only_found: bool) -> None:
        """Mask the fish (box + margin for the shadow) out of the samples where it was found.

        With ``only_found`` (and at least 3 found) the other samples are left out
        entirely: where the fish rests they would put it into the median.
        """
        bg = self.bg
        bg.reset_exclusions()
        found = [c for c in chosen if c is not None]
        # where an unfound fish can be: near the path of the found ones
        reach = 0.6 / self.geo.mpp
        if found:
            box = (min(c.bbox[0] for c in found) - reach, min(c.bbox[1] for c in found) - reach,
                   max(c.bbox[2] for c in found) + reach, max(c.bbox[3] for c in found) + reach)
        typical = float(np.median([c.area_px for c in found])) if found else 0.0
        L, Wt = self.geo.tank_size_m
        for k, c in enumerate(chosen):
            if c is not None:
                # partial: smaller than the typical detection, and not because a tank wall
                # cuts it (there the fish's full length is not where the axis points)
                u = int(np.clip(c.centroid[0], 0, self.W - 1))
                v = int(np.clip(c.centroid[1], 0, self.H - 1))
                xw, yw = float(self.X[v, u]), float(self.Y[v, u])
                away = min(xw, L - xw, yw, Wt - yw) > 0.6 * self.body_length
                partial = c.area_px < 0.85 * typical and away
                levels, origin = self._exclusion_mask(c, partial=partial)
                bg.exclude_levels(k, levels, origin)
            elif only_found and len(found) >= 3:
                bg.exclude(k, *box, level=0)

    def _exclusion_mask(self, c: _Candidate,
                        partial: bool = False) -> tuple[np.ndarray, tuple[int, int]]:  # fmt: skip
        """Full-resolution validity levels around a candidate and their origin: 0 on the
        fish (+ blur margin), 1 up to ``exclusion_margin_m`` (shadow zone), 2 beyond."""
        step = self.step
        o = step // 2
        mask = c.mask
        r_near = 0.03 / self.geo.mpp + 2.0
        r_far = max(self.opts.exclusion_margin_m / self.geo.mpp, r_near + 1.0)
        # A coarse detection may hold only part of the fish (the body split at a caustic
        # or a thin, faint stretch): the rest would stay in the sample and contaminate the
        # median and MAD exactly where the fish swims next (the head then vanishes
        # from the foreground and the silhouette is cut).  The blob's major axis is
        # extended to a body length both ways and masked too, for a detection smaller
        # than the typical one (``partial``).
        half_len = 0.55 * self.body_length / self.geo.mpp if partial else 0.0
        pad = int(math.ceil(r_far + half_len)) + 1
        up = cv2.resize(mask, (mask.shape[1] * step, mask.shape[0] * step),
                        interpolation=cv2.INTER_NEAREST)  # fmt: skip
        up = cv2.copyMakeBorder(up, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        mom = cv2.moments(up, binaryImage=True)
        if partial and mom["m00"] > 0:
            mx, my = mom["m10"] / mom["m00"], mom["m01"] / mom["m00"]
            ang = 0.5 * math.atan2(2 * mom["mu11"], mom["mu20"] - mom["mu02"])
            ex, ey = half_len * math.cos(ang), half_len * math.sin(ang)
            width = max(3, int(round(0.05 / self.geo.mpp)))
            cv2.line(up, (int(round(mx - ex)), int(round(my - ey))),
                     (int(round(mx + ex)), int(round(my + ey))), 1, width)  # fmt: skip
        dist = cv2.distanceTransform((up == 0).astype(np.uint8), cv2.DIST_L2, 3)
        x0 = c.mask_origin[0] * step + o - step // 2 - pad
        y0 = c.mask_origin[1] * step + o - step // 2 - pad
        levels = np.where(dist <= r_near, 0, np.where(dist <= r_far, 1, 2)).astype(np.uint8)
        return levels, (x0, y0)

    def _find_in_samples(self, samples: list[np.ndarray], lo: BackgroundModel,
                         app: Appearance, near: list[_Candidate | None] | None = None,
                         spatial: bool = False) -> list[_Candidate | None]:  # fmt: skip
        cands = [_coarse_candidates(s, lo, self.step, app, self.nominal_px, spatial=spatial)
                 for s in samples]  # fmt: skip
        best: list[_Candidate | None] = []
        for k, cs in enumerate(cands):
            ok = [c for c in cs if c.elong >= 1.6 and 0.3 <= c.area_px / self.nominal_px <= 3.0]
            if near is not None and near[k] is not None:
                ref = near[k].centroid
                ok = [c for c in ok if math.hypot(c.centroid[0] - ref[0],
                                                  c.centroid[1] - ref[1]) < 0.3 / self.geo.mpp]
            best.append(min(ok, key=lambda c: abs(math.log(c.area_px / self.nominal_px)))
                        if ok else None)  # fmt: skip
        found = [c for c in best if c is not None]
        if len(found) < 2:
            return best
        delta = np.median(np.stack([c.delta for c in found]), axis=0)
        area = float(np.median([c.area_px for c in found]))
        out: list[_Candidate | None] = []
        for cs in cands:
            ok = [c for c in cs if c.elong >= 1.4]
            if not ok:
                out.append(None)
                continue
            c = min(ok, key=lambda c: _feature_distance(c, delta, area))
            out.append(c if _feature_distance(c, delta, area) < 0.8 else None)
        return out

    def _appearance(self, samples: list[np.ndarray], lo: BackgroundModel,
                    chosen: list[_Candidate | None]) -> Appearance:  # fmt: skip
        """Fish colour, contrast direction and kernel parameters from the samples."""
        opts = self.opts
        step = self.step
        o = step // 2
        fish_pix, bg_pix = [], []
        for s, c in zip(samples, chosen, strict=True):
            if c is None:
                continue
            view = lowres_view(s, step)
            x0, y0, x1, y1 = ((v - o) // step for v in c.bbox)
            x0, y0 = max(0, x0), max(0, y0)
            sub = view[y0:y1, x0:x1].astype(np.float32)
            med = lo.med[y0:y1, x0:x1]
            sig = 1.4826 * lo.madc[y0:y1, x0:x1] + opts.noise_floor
            z = (np.abs(sub - med) / sig).max(axis=2)
            m = (z > opts.t_any).astype(np.uint8)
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
        F = np.concatenate(fish_pix).astype(np.float64)
        B = np.concatenate(bg_pix).astype(np.float64)
        delta = np.median(F - B, axis=0)
        fish = np.median(F, axis=0)
        # floor variability: differences of the samples to the median at fish-free pixels
        rng = np.random.default_rng(0)
        es = []
        for k, s in enumerate(samples):
            view = lowres_view(s, step)
            valid = lo.valid_mask(k) >= 2
            yy, xx = np.nonzero(valid)
            if yy.size == 0:
                continue
            pick = rng.choice(yy.size, size=min(4000, yy.size), replace=False)
            e = view[yy[pick], xx[pick]].astype(np.float64) - lo.med[yy[pick], xx[pick]]
            sig = 1.4826 * lo.madc[yy[pick], xx[pick]] + opts.noise_floor
            keep = (np.abs(e) / sig).max(axis=1) < 4.0  # spikes (glitter) are not "floor"
            es.append(e[keep])
        E = np.concatenate(es) if es else np.zeros((0, 3))
        cov = np.cov(E.T) if len(E) > 10 else np.eye(3)
        cov = cov + opts.noise_floor**2 * np.eye(3)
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
        shadow_min = 1.0 - min(0.95, 1.5 * opts.max_shadow)
        glare_on = not bool(np.all(delta > 0))
        if not glare_on:
            self.warnings.append(
                "the fish is brighter than the floor in every channel: glare cannot be told "
                "from the fish by colour (glare rejection by shape only)"
            )
        # A shadow darkens the floor by up to max_shadow; seen along d it looks like
        # alpha = max_shadow (B . d) / ((B - C) . d).  The binary silhouette must lie above
        # that level or the shadow's core joins the fish (the soft band still places the
        # outline with sub-pixel accuracy).
        b_typ = np.median(B, axis=0)
        a_shadow = float(opts.max_shadow * (b_typ @ d) / min((b_typ - fish) @ d, -1e-9))
        a_shadow = max(0.0, a_shadow)
        a_bin = float(np.clip(a_shadow + 0.1, opts.a_bin, 0.85))
        params = _kernel_params(opts, shadow_min=shadow_min, glare_on=glare_on,
                                den_min=max(0.25 * den_typ, 3.0), a_bin=a_bin,
                                veto_dark=bool(np.any(delta > 10.0)))  # fmt: skip
        return Appearance(d=d, fish=fish, delta=delta, params=params,
                          area_m2=float("nan"), snr=snr)  # fmt: skip

    # ---- per frame ------------------------------------------------------------------------
    def _measure(self, frame: np.ndarray, roi: tuple[int, int, int, int],
                 prior_px: tuple[float, float] | None, prior_u: tuple[float, float] | None,
                 keep: bool, prior_c: tuple[float, float] | None = None,
                 ) -> Measurement | None:  # fmt: skip
        # Until the running reference exists (5 frames), the fish's area as seen in the
        # background samples: without one, the pieces a floor line cut the fish into are
        # not joined, the first frames measure the piece nearest the prediction, and that
        # piece's area becomes the reference that keeps them unjoined (seed-2 tank,
        # JN3_w22_xi10: 34 frames of the front half, tracked tail-first).
        ref_area = self.ref_area or self.learn_area

        def run(app: Appearance, roi: tuple[int, int, int, int]
                ) -> tuple[Measurement | None, str]:  # fmt: skip
            return measure_frame(frame, roi, self.bg, app, self.X, self.Y, self.geo,
                                 area=self.area, prior_px=prior_px, prior_u=prior_u,
                                 prior_c=prior_c,
                                 ref_area_px=ref_area, nose_offset_m=self.nose_est,
                                 keep_contour=keep, sat_level=self.opts.sat_level)  # fmt: skip

        m, why = run(self.app, roi)
        if why == "roi_border":
            grow = 0.3 * self.body_length / self.geo.mpp
            roi = _expand(roi, grow, self.W, self.H)
            m, why = run(self.app, roi)
        if m is not None and self._window_dev(m) > 1.0:
            # The head window is larger than the robot's: most often a shadow (or a floor
            # darker than the background median) joined the silhouette along one flank.
            # A stricter silhouette level cuts it off; the soft band still places the
            # outline.  Kept only when it restores the rigid head's shape.
            strict = self._strict_app()
            m2, _ = run(strict, roi)
            if m2 is not None and self._window_dev(m2) < self._window_dev(m):
                m = m2
        return m

    def _window_dev(self, m: Measurement) -> float:
        """Head-window shape deviation from the trial's running reference, in tolerances
        (> 1: not the rigid head's shape); 0 until the reference exists."""
        ref = self.win_ref
        if ref is None:
            return 0.0
        (a, w), (ta, tw) = ref
        da = abs(m.win_area_m2 / a - 1.0) / ta
        dw = abs(m.win_width_m / w - 1.0) / tw
        return float(max(da, dw)) if math.isfinite(da + dw) else 0.0

    def _strict_app(self) -> Appearance:
        if self._strict is None:
            p = self.app.params.copy()
            p[4] = min(0.9, p[4] + 0.25)  # silhouette level
            p[5] = max(p[5], 0.8 - 0.5 * self.opts.max_shadow)  # shadows up to ~deeper
            self._strict = Appearance(d=self.app.d, fish=self.app.fish, delta=self.app.delta,
                                      params=p, area_m2=self.app.area_m2, snr=self.app.snr)
        return self._strict

    def _global(self, frame: np.ndarray, last: Measurement | None, gap_s: float
                ) -> _Candidate | None:  # fmt: skip
        cands = _coarse_candidates(frame, self.lo, self.step, self.app, self.nominal_px)
        cands = [c for c in cands if c.elong >= 1.4]
        if not cands:
            return None
        area = self.ref_area if self.ref_area else self.nominal_px

        def cost(c: _Candidate) -> float:
            f = _feature_distance(c, self.app.delta, area, self.elong_ref)
            if last is not None:
                # the robot swims < 1.5 m/s: far candidates are penalised, not excluded
                reach = (0.3 + 1.5 * gap_s) / self.geo.mpp
                dd = math.hypot(c.centroid[0] - last.centroid_px[0],
                                c.centroid[1] - last.centroid_px[1])  # fmt: skip
                f += max(0.0, dd / reach - 1.0)
            return f

        best = min(cands, key=cost)
        return best if cost(best) < 1.5 else None

    def track_frame(self, slot: int, raw: np.ndarray) -> Measurement | None:
        """Track one frame (frames in order); the fish's measurement or None (lost)."""
        opts = self.opts
        fps = self.fps
        frame = _work(raw, self.bin)
        last = self.last
        gap = int(slot - self.last_slot)
        max_gap = _max_gap(opts, fps)
        margin0 = self.roi_margin
        meas = None
        prior_u = (last.ux, last.uy) if last is not None and gap <= max_gap else None
        if last is not None and gap <= 3:
            vel, vel_w = self._vel, self._vel_w
            shift = (vel[0] * gap, vel[1] * gap)
            roi = _expand(last.bbox, margin0 + 0.5 * math.hypot(*shift), self.W, self.H, shift)
            pred = (last.centroid_px[0] + shift[0], last.centroid_px[1] + shift[1])
            pc = (last.cx + vel_w[0] * gap, last.cy + vel_w[1] * gap)
            meas = self._measure(frame, roi, pred, prior_u, True, pc)
        if meas is None:
            cand = self._global(frame, last, gap / fps if last is not None else 0.0)
            if cand is not None:
                roi = _expand(cand.bbox, margin0, self.W, self.H)
                meas = self._measure(frame, roi, cand.centroid, prior_u, True)
        if meas is None:
            return None
        if last is not None and gap <= 3:
            self._vel = ((meas.centroid_px[0] - last.centroid_px[0]) / gap,
                         (meas.centroid_px[1] - last.centroid_px[1]) / gap)  # fmt: skip
            self._vel_w = ((meas.cx - last.cx) / gap, (meas.cy - last.cy) / gap)
        else:
            self._vel = self._vel_w = (0.0, 0.0)
        if prior_u is None:
            self._seg_start = int(slot)
        self.last, self.last_slot = meas, int(slot)
        self._areas.append(meas.area_px)
        if len(self._areas) in (5, 20, 60) or len(self._areas) % 200 == 0:
            a = np.asarray(self._areas)
            near = a[(a > 0.5 * self.learn_area) & (a < 2.0 * self.learn_area)]
            self.ref_area = float(np.median(near)) if near.size >= 5 else self.learn_area
        if (meas.glare_frac <= opts.reflection_glare_frac
                and meas.washed_frac <= opts.washed_frac and not meas.touches_frame
                and math.isfinite(meas.win_area_m2 + meas.win_width_m)):  # fmt: skip
            self._win.append((meas.win_area_m2, meas.win_width_m))
            if len(self._win) in (15, 60) or len(self._win) % 200 == 0:
                self.win_ref = _window_reference(np.asarray(self._win), opts)
        self._pool.append(meas)
        if len(self._pool) in (10, 40, 150):
            # running nose calibration (places J1 for the fin-tip search)
            est = nose_offset(np.concatenate([m.nose_s for m in self._pool]),
                              np.concatenate([m.nose_t for m in self._pool]),
                              np.concatenate([m.nose_a for m in self._pool]), self.geo.mpp)
            if math.isfinite(est):
                self.nose_est = est
        self._keep_fit_pixels(slot, meas)
        return meas

    @property
    def roi_margin(self) -> float:
        """Margin (work pixels) by which the last box is grown into the next ROI."""
        return max(5.0, 0.04 / self.geo.mpp)

    def keep_refound(self, m: Measurement) -> None:
        """Keep the fit pixels of a frame found after tracking (flagged until its
        head-template fit recovers it); none when its blob touches the frame."""
        src, m.fit_src = m.fit_src, None
        if src is not None and not m.touches_frame:
            m.fit_px = self.candidate_pixels(src)

    def _fit_rims(self) -> tuple[int, int]:
        """A frame's fit pixels: glare rim and glare zone (work pixels)."""
        return self.opts.fit_glare_rim_px, self.opts.fit_glare_zone_px

    def candidate_pixels(self, src: Callable[..., Callable[[], FitPixels]]
                         ) -> Callable[[], FitPixels]:  # fmt: skip
        """The fit pixels of a frame the glare recovery may fit (``src`` is its
        measurement's ``fit_src``): as the template's frames', plus the last-resort ones
        (``fit_relaxed_px``)."""
        return src(*self._fit_rims(), self.opts.fit_relaxed_px)

    def _keep_fit_pixels(self, slot: int, meas: Measurement) -> None:
        """Template learning and calibration from clear frames; the pixels of frames
        whose pose may be compromised (glare, a misshapen head window) are kept for a
        template fit at the end."""
        opts = self.opts
        src, meas.fit_src = meas.fit_src, None  # the frame's buffer is recycled later
        if src is None or meas.touches_frame:
            return
        dev = self._window_dev(meas)
        ratio = meas.area_px / self.ref_area if self.ref_area else 1.0
        rims = self._fit_rims()
        # a superset of the frames _finish may flag (its references are the trial's);
        # before the running window reference exists every frame may be (its shape
        # cannot be judged yet)
        affected = (self.win_ref is None
                    or meas.glare_frac > 0.5 * opts.reflection_glare_frac
                    or meas.washed_frac > 0.5 * opts.washed_frac or dev > 0.3
                    or not opts.area_tolerance[0] <= ratio <= opts.area_tolerance[1])
        if affected:
            if max(meas.glare_frac, meas.washed_frac) <= opts.fit_max_glare:
                meas.fit_px = self.candidate_pixels(src)
                self.spec.candidate(slot, meas)
            return
        self.spec.trusted(slot, meas)
        # clear view (a little glare is masked out of the pixels): every other such
        # frame teaches the template (up to 80), every other one is kept (up to 40) to
        # measure how well the fit does on clean frames
        if slot % 2 == 0 and len(self.template_frames) < _TEMPLATE_FRAMES:
            self.template_frames.append((slot, meas, src(*rims)))
        elif slot % 2 == 1 and len(self.calib) < _CALIB_FRAMES:
            self.calib.append((slot, meas, src(*rims)))
        else:
            return
        if (not self.spec.started and len(self.template_frames) == _TEMPLATE_FRAMES
                and len(self.calib) == _CALIB_FRAMES):  # fmt: skip
            # both lists are now fixed: the template and the calibration fits are known
            self.spec.start(self.template_frames, self.calib)

    def remeasure_flipped(self, frames: list[tuple[int, np.ndarray]],
                          recs: dict[int, Measurement | None]) -> list[int]:  # fmt: skip
        """Measure ``frames`` again with the opposite head direction; the slots changed."""
        done = []
        prev_u: tuple[float, float] | None = None
        for slot, raw in frames:
            r = recs.get(slot)
            if r is None:
                continue
            pu = (-r.ux, -r.uy) if prev_u is None else prev_u
            roi = _expand(r.bbox, max(6.0, 0.05 / self.geo.mpp), self.W, self.H)
            m = self._measure(_work(raw, self.bin), roi, r.centroid_px, pu, True)
            if m is not None:
                m.fit_src = None  # (not kept: a flipped frame is no template candidate)
                recs[slot] = m
                prev_u = (m.ux, m.uy)
                done.append(slot)
                if slot == self.last_slot:
                    self.last = m
        return done

    def bank(self, raw: np.ndarray, meas: Measurement) -> None:
        """Replace the oldest background sample by this frame, the fish's box masked out."""
        frame = _full(_work(raw, self.bin))
        frame = frame.copy() if frame is raw else frame
        x0, y0, x1, y1 = meas.bbox
        near = 0.03 / self.geo.mpp + 2.0
        far = max(self.opts.exclusion_margin_m / self.geo.mpp, near + 1.0)
        boxes = [(x0 - far, y0 - far, x1 + far, y1 + far, 1),
                 (x0 - near, y0 - near, x1 + near, y1 + near, 0)]  # fmt: skip
        k = self._bank_next
        self.sample_ids.discard(id(self.bg.samples[k]))
        self.bg.replace_sample(k, frame, boxes)
        self._bank_next = (k + 1) % len(self.bg.samples)


def _window_reference(w: np.ndarray, opts: TrackOptions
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
    tol = (max(opts.window_area_tolerance, 6.0 * float(rstd[0])),
           max(opts.window_width_tolerance, 6.0 * float(rstd[1])))  # fmt: skip
    return (float(med[0]), float(med[1])), tol


def _runs_of(slots: Sequence[int]) -> list[tuple[int, int]]:
    """Consecutive runs ``(first, last)`` of sorted frame indices."""
    out: list[tuple[int, int]] = []
    for v in sorted(slots):
        if out and v == out[-1][1] + 1:
            out[-1] = (out[-1][0], v)
        else:
            out.append((v, v))
    return out


def _head_tail_runs(tr: _Tracker, recs: dict[int, Measurement | None],
                    fps: float) -> set[int]:  # fmt: skip
    """Frames tracked tail-first, judged over whole runs of consistent heading.

    The check at the start of a segment sees only its first frames, which may be poor
    (glare, a blob cut by a background that still holds the resting fish); continuity
    then carries a wrong sign through the whole segment, and a bad stretch can swap head
    and tail in the middle of one.  Here every segment is split where the heading jumps
    by more than 90 deg between consecutive tracked frames; each run is judged by the
    evidence of all its frames: the body shape of well-measured frames (the thin tail
    skews the mass backwards), and where that is unclear also the swimming direction
    (the robot swims head first); a run with little evidence takes the sign that is
    continuous with its neighbour's (corrected) heading.

    A heading can also turn round a little at a time (a glare passage hides the body
    for a while and the measured axis drifts), with no jump to cut at: a run is also
    split where its body-shape evidence changes sign (:func:`_shape_splits`), so the
    frames before and after are judged apart.
    """
    opts = tr.opts
    slots = np.array(sorted(i for i, r in recs.items() if r is not None), dtype=int)
    if slots.size < 2:
        return set()
    ref_area = float(np.median([recs[i].area_px for i in slots]))
    lo_a, hi_a = opts.area_tolerance
    max_gap = _max_gap(opts, fps)
    half = max(2, int(round(0.2 * fps)))  # swimming direction over ~0.4 s
    min_disp = 0.08 * 2 * half / fps  # at least ~8 cm/s

    def shape_of(r: Measurement) -> float:
        # a well-measured frame's vote: the tail's side of the mass (clipped skew)
        if (r.glare_frac <= opts.reflection_glare_frac
                and lo_a <= r.area_px / ref_area <= hi_a and not r.touches_frame):
            return float(np.clip(r.skew, -0.5, 0.5))
        return 0.0

    runs: list[np.ndarray] = []
    for seg in _segments(slots, max_gap):
        u = np.array([[recs[i].ux, recs[i].uy] for i in seg])
        cosd = np.sum(u[1:] * u[:-1], axis=1)
        cuts = np.flatnonzero(cosd < 0.0) + 1
        for run in np.split(seg, cuts):
            votes = np.array([shape_of(recs[i]) for i in run])
            runs.extend(np.split(run, _shape_splits(votes, opts.flip_split_evidence)))
    evid = []
    for run in runs:
        rs = [recs[i] for i in run]
        shape = sum(shape_of(r) for r in rs)
        c = np.array([[r.cx, r.cy] for r in rs])
        u = np.array([[r.ux, r.uy] for r in rs])
        motion = 0.0
        for j in range(half, len(rs) - half):
            d = c[j + half] - c[j - half]
            nd = float(np.hypot(*d))
            if nd > min_disp:
                motion += float(np.clip(d @ u[j] / nd, -1.0, 1.0))
        # the body shape decides where it is clear (a fish can be pushed backwards, a
        # video reversed); the swimming direction only where the shape is unclear
        evid.append(shape if abs(shape) >= 1.5 else shape + 0.5 * motion)
    sign = [0] * len(runs)  # +1 keep, -1 flip, 0 undecided
    for k, e in enumerate(evid):
        if abs(e) >= 2.0:
            sign[k] = 1 if e > 0 else -1
    # undecided runs: continuous with a decided neighbour (forward, then backward)
    for order in (range(len(runs)), range(len(runs) - 1, -1, -1)):
        prev = None
        for k in order:
            if sign[k] != 0:
                prev = k
                continue
            if prev is None:
                continue
            a, b = (runs[prev][-1], runs[k][0]) if prev < k else (runs[prev][0], runs[k][-1])
            if abs(int(a) - int(b)) > max_gap:
                prev = None
                continue
            ra, rb = recs[int(a)], recs[int(b)]
            same = ra.ux * rb.ux + ra.uy * rb.uy >= 0.0
            sign[k] = sign[prev] if same else -sign[prev]
            prev = k
    out: set[int] = set()
    for run, sg in zip(runs, sign, strict=True):
        if sg < 0:
            out.update(int(i) for i in run)
    return out


def _shape_splits(votes: np.ndarray, min_evidence: float) -> list[int]:
    """Where a run's per-frame body-shape votes change sign: the split indices.

    ``votes`` are positive where the head is where the heading points.  When the run
    holds a stretch of each sign with at least ``min_evidence`` (the contiguous frames
    with the largest sum, and those with the smallest), the stretch of the sign the
    whole run disagrees with (the smallest sum when the run's total is positive) is cut
    out, and each piece is split again the same way.  A short contrary wobble inside a
    long run carries less than ``min_evidence`` and stays.  Returns the sorted indices
    (``np.split`` convention); none when ``min_evidence`` <= 0 or nothing qualifies.
    """
    if min_evidence <= 0 or votes.size < 2:
        return []

    def extreme(w: np.ndarray) -> tuple[float, int, int]:
        # the contiguous stretch [a, b) with the largest sum of w (Kadane, prefix sums)
        c = np.concatenate([[0.0], np.cumsum(w)])
        best, a_best, b_best, lo, a = -np.inf, 0, 0, np.inf, 0
        for b in range(1, c.size):
            if c[b - 1] < lo:
                lo, a = c[b - 1], b - 1
            if c[b] - lo > best:
                best, a_best, b_best = c[b] - lo, a, b
        return float(best), a_best, b_best

    pos, neg = extreme(votes), extreme(-votes)
    if pos[0] < min_evidence or neg[0] < min_evidence:
        return []
    _, a, b = neg if votes.sum() >= 0 else pos
    cuts = [k for k in (a, b) if 0 < k < votes.size]
    out: list[int] = []
    lo = 0
    for k in cuts + [votes.size]:
        out += [lo + j for j in _shape_splits(votes[lo:k], min_evidence)]
        if k < votes.size:
            out.append(k)
        lo = k
    return out


def _decoded_slots(tr: _Tracker, path: Path, slots: Collection[int]):
    """Decode the video again with the trial's reader; yield ``(slot, frame)`` for the
    wanted slots in order (each frame is valid until the next step) and stop after the
    last of them."""
    last = max(slots)
    stream = open_stream(path, decoder=tr.opts.decoder, max_frames=last + 1, queue_size=16,
                         decoder_threads=tr.opts.decoder_threads)  # fmt: skip
    try:
        for slot, raw in stream:
            slot = int(slot)
            if slot in slots:
                yield slot, raw
            stream.release(raw)
            if slot >= last:
                break
    finally:
        stream.close()


def _remeasure_slots(tr: _Tracker, path: Path, slots: set[int],
                     recs: dict[int, Measurement | None]) -> list[int]:  # fmt: skip
    """Decode the video again and measure ``slots`` with the opposite head direction."""
    done: list[int] = []
    for slot, raw in _decoded_slots(tr, path, slots):
        r = recs.get(slot)
        if r is not None:
            roi = _expand(r.bbox, max(6.0, 0.05 / tr.geo.mpp), tr.W, tr.H)
            m = tr._measure(_work(raw, tr.bin), roi, r.centroid_px, (-r.ux, -r.uy), True)
            if m is not None and m.ux * r.ux + m.uy * r.uy < 0.0:
                m.fit_src = None
                recs[slot] = m
                done.append(slot)
    return done


def _segments(slots: np.ndarray, max_gap: int) -> list[np.ndarray]:
    """Split sorted frame indices into runs whose gaps are at most ``max_gap``."""
    if slots.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(slots) > max_gap) + 1
    return np.split(slots, cuts)


def track_video(
    video_path: str | Path,
    sidecar: Sidecar | str | Path,
    *,
    options: TrackOptions | None = None,
    progress=None,
) -> TrackResult:
    """Track the robot fish in one video.

    Parameters
    ----------
    video_path
        the trial video.
    sidecar
        validated :class:`~pipeline.contract.Sidecar` or the path of ``<trial_id>.json``.
    options : keyword-only
        :class:`TrackOptions`.
    progress : keyword-only
        tqdm-like object; ``update(1)`` per tracked frame (``total`` is set from the
        container's frame count, a hint only).

    Returns
    -------
    TrackResult

    Raises
    ------
    PipelineError
        one line naming the file and the fix: unreadable / zero-frame video, sidecar
        problems, calibration for another resolution, no frame rate, fish never found.

    Notes
    -----
    The video is decoded once, in a reader thread.  The first ``buffer_s`` seconds are
    kept in memory (longer while the fish has not yet swum away from where it rested) to
    learn the background and the fish's appearance; then every frame is tracked as it
    arrives and handed back to the reader, except a short ring (head-tail corrections)
    and a bank of recent frames that keeps the background median current.
    """
    opts = options or TrackOptions()
    reset_peak_rss()
    t_start = time.perf_counter()
    video_path = Path(video_path)
    if not isinstance(sidecar, Sidecar):
        sidecar_path = Path(sidecar)
        sidecar = load_sidecar(sidecar_path)
    else:
        sidecar_path = video_path.with_suffix(".json")
    sampled = opts.sample_decoder and (
        opts.decoder == "pyav" or (opts.decoder == "auto" and pyav_available()))
    # The OpenCV reader may run half a second ahead: every queued frame is a full BGR
    # frame, and a 64-frame queue held 0.18 GB more at 1280x1024 (1.48 -> 1.30 GB peak)
    # without being faster, measured on the virtual tank's videos; its buffer frames
    # are pre-faulted in a helper thread.  The PyAV reader decodes ahead into
    # ``reader_queue_mb`` of 4:2:0 frames while the background is learnt (its core is
    # otherwise idle then).
    stream = open_stream(video_path, decoder=opts.decoder, max_frames=opts.max_frames,
                         queue_size=_QUEUE, queue_mb=opts.reader_queue_mb,
                         decoder_threads=opts.decoder_threads,
                         process=opts.decoder_process,
                         prefault=0 if sampled else _expected_buffer(video_path, sidecar, opts)
                         + _QUEUE)  # fmt: skip
    try:
        return _track_stream(stream, sidecar, sidecar_path, opts, progress, t_start)
    finally:
        stream.close()


def _learn_from_sampler(tr: _Tracker, stream: Stream, fps: float,
                        need: float) -> int:  # fmt: skip
    """Learn from samples a second decoder takes from the first frames; the frames of
    the learning window, or 0 when the buffer must be used (OpenCV reader, option off).

    The window and its growth are the buffer's, frame for frame (see the caller)."""
    opts = tr.opts
    if not opts.sample_decoder or isinstance(stream, FrameStream):
        return 0
    sampler = WindowSampler(stream.path, n=max(5, opts.n_samples))
    step_n = max(30, int(round(opts.buffer_s * fps)))
    limit = max(step_n, int(round(opts.max_buffer_s * fps)))
    # the reader decodes ahead meanwhile (started at once: deferring it until the
    # samples were in gave the sampler both cores but lost 0.02-0.1 of the throughput
    # ratio on 2 trials x 2 x 3 rounds)
    samples, ended = sampler.take(step_n)
    if len(samples) < 2:
        return 0  # nothing decodes: the reader says why
    n_now = sampler.decoded
    tr.learn([f for _, f in samples])
    while not ended and n_now < limit and tr.buffer_travel_m < need:
        if tr.found and tr.buffer_travel_m > 0.05:
            target = int(1.3 * n_now * need / tr.buffer_travel_m)
        else:
            target = 2 * n_now
        samples, ended = sampler.take(min(limit, max(target, n_now + step_n // 2)))
        n_now = sampler.decoded
        tr.learn([f for _, f in samples])
    return n_now


def _expected_buffer(video_path: Path, sidecar: Sidecar, opts: TrackOptions) -> int:
    """Frames the learning buffer will hold (from the header: a hint for pre-faulting)."""
    cap = cv2.VideoCapture(str(video_path))
    try:
        fps = sidecar.fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    finally:
        cap.release()
    want = int(round(opts.buffer_s * float(fps)))
    if math.isfinite(n) and n > 0:
        want = min(want, int(n))
    return max(0, min(want, 2000))


def _track_stream(stream: Stream, sidecar: Sidecar, sidecar_path: Path,
                  opts: TrackOptions, progress, t_start: float) -> TrackResult:  # fmt: skip
    check_frame_size(sidecar, stream.width, stream.height, path=sidecar_path)
    warnings: list[str] = []
    if sidecar.fps is not None:
        fps = float(sidecar.fps)
        cfps = stream.container_fps
        if cfps is not None and abs(cfps - fps) > 0.01 * fps:
            warnings.append(
                f"fps mismatch: container says {cfps:g} fps, sidecar says {fps:g} fps; the "
                f"sidecar's value is used (t = frame / {fps:g})"
            )
    elif stream.container_fps is not None:
        fps = stream.container_fps
    else:
        raise PipelineError(
            f"{sidecar_path}: key 'fps' missing and the video reports no frame rate; add "
            f"\"fps\": <frames per second> to the sidecar"
        )
    if progress is not None and hasattr(progress, "total") and stream.header_frames:
        progress.total = stream.header_frames
    tr = _Tracker(stream.width, stream.height, fps, sidecar, opts, str(stream.path))
    frames_iter = iter(stream)
    buffer: list[tuple[int, np.ndarray]] = []
    step_n = max(30, int(round(opts.buffer_s * fps)))
    limit = max(step_n, int(round(opts.max_buffer_s * fps)))
    exhausted = False

    def fill(n: int) -> None:
        nonlocal exhausted
        for item in frames_iter:
            # a frame of a process reader's ring is copied: the buffer may hold more
            # frames than the ring
            buffer.append((item[0], stream.own(item[1])))
            if len(buffer) >= n:
                return
        exhausted = True

    t_learn = time.perf_counter()
    c_learn = time.thread_time()
    need = tr.body_length + 2 * opts.exclusion_margin_m
    # frames of the learning window: not banked into the background (they are what it
    # was learnt from)
    learn_frames = _learn_from_sampler(tr, stream, fps, need)
    learn_source = "sampler" if learn_frames else "buffer"
    if not learn_frames:
        fill(step_n)
        if not buffer:
            fill(1)  # raises "no frame could be decoded"
        tr.learn([f for _, f in buffer])
    # the background where the fish rested is reliable only once it has left: keep
    # buffering (up to max_buffer_s) until it has swum a body length and a margin
    while (not learn_frames and not exhausted and len(buffer) < limit
           and tr.buffer_travel_m < need):  # fmt: skip
        # jump to where the fish's pace says it will have travelled far enough (each
        # re-learn costs as much as decoding ~50 frames), at least doubling otherwise
        n_now = len(buffer)
        if tr.found and tr.buffer_travel_m > 0.05:
            target = int(1.3 * n_now * need / tr.buffer_travel_m)
        else:
            target = 2 * n_now
        fill(min(limit, max(target, n_now + step_n // 2)))
        tr.learn([f for _, f in buffer])
    if not tr.found:
        raise PipelineError(
            f"{stream.path}: fish never found (no elongated fish-sized blob that recurs in "
            f"the first {max(len(buffer), learn_frames) / fps:.0f} s); check that the robot "
            f"is in view, that the sidecar belongs to this video, and that the robot moves"
        )
    t_track = time.perf_counter()
    c_track = time.thread_time()
    if tr.buffer_travel_m < 0.3 * tr.body_length:
        warnings.append(
            f"the fish moved only {tr.buffer_travel_m:.2f} m while the background was "
            f"learnt: where it rested the background is uncertain"
        )

    recs: dict[int, Measurement | None] = {}
    ring: collections.deque = collections.deque()
    ring_len = 20
    bank_every = max(1, int(round(opts.bank_every_s * fps)))
    n_buffer = len(buffer) if buffer else learn_frames
    seg: dict[str, Any] = {"start": -1, "skews": [], "checked": False}
    events: list[dict[str, Any]] = []

    def retire(item: tuple[int, np.ndarray]) -> None:
        if id(item[1]) not in tr.sample_ids:
            stream.release(item[1])

    def handle(slot: int, frame: np.ndarray, from_buffer: bool) -> None:
        meas = tr.track_frame(slot, frame)
        recs[slot] = meas
        tr.spec.advance(slot)
        ring.append((slot, frame))
        if len(ring) > ring_len:
            retire(ring.popleft())
        if progress is not None:
            progress.update(1)
        if meas is None:
            return
        # ---- head-tail: the body shape checks the heading carried by continuity --------
        if tr._seg_start != seg["start"]:
            seg.update(start=tr._seg_start, skews=[], checked=False)
            while ring and ring[0][0] < seg["start"]:
                retire(ring.popleft())
        seg["skews"].append(meas.skew)
        # Continuity cannot swap head and tail from one frame to the next (the robot
        # does not turn by 180 deg in 1/30 s); only the start of a segment can be wrong.
        # After 6 frames the body shape (the long thin tail skews the mass backwards)
        # confirms the segment's sign or the segment is re-measured the other way round.
        sk = seg["skews"]
        if not seg["checked"] and len(sk) >= 6:
            seg["checked"] = True
            if float(np.median(sk)) < -0.05:
                redo = [(sl, fr) for sl, fr in ring if sl >= seg["start"]]
                done = tr.remeasure_flipped(redo, recs)
                if done:
                    events.append({"frames": [done[0], done[-1]], "reason": "body shape"})
                    seg["skews"] = [recs[sl].skew for sl in done if recs[sl] is not None]
        if seg["checked"]:
            # the ring serves only this check: held decoded frames push the decoder's
            # next frames into memory out of cache (holding 20 cost it 0.12 s on a
            # 412-frame trial, 0.62 -> 0.74 s, measured)
            while ring:
                retire(ring.popleft())
        # ---- bank: a recent frame replaces the oldest background sample ---------------
        if not from_buffer and slot % bank_every == 0 and tr.ref_area:
            if 0.7 <= meas.area_px / tr.ref_area <= 1.4:
                tr.bank(frame, meas)

    for slot, frame in buffer:
        handle(int(slot), frame, True)
    buffer.clear()  # the ring and the samples still hold what they need
    if not exhausted:
        spec = tr.spec
        for slot, frame in frames_iter:
            handle(int(slot), frame, int(slot) < learn_frames)
            # the decoder is behind: a template fit the recovery will want meanwhile
            while spec.pending and not stream.ready():
                spec.run_one()
    while ring:
        retire(ring.popleft())
    # ---- head-tail over whole runs: body shape and swimming direction ------------------
    flip = _head_tail_runs(tr, recs, fps)
    if flip:
        done = _remeasure_slots(tr, stream.path, flip, recs)
        for a, b in _runs_of(done):
            events.append({"frames": [a, b], "reason": "body shape and swimming direction"})
    t_post = time.perf_counter()
    c_post = time.thread_time()
    result = _finish(tr, stream, recs, fps, warnings, events)
    t_end = time.perf_counter()
    c_end = time.thread_time()
    n_dec = stream.n_decoded
    result.summary["buffer_frames"] = n_buffer
    result.summary["learn_source"] = learn_source
    result.summary["decoder"] = {AvFrameStream: "pyav", ProcFrameStream: "pyav-process"}.get(
        type(stream), "opencv")
    result.summary["peak_rss_mb"] = peak_rss_mb()
    result.summary["timing"] = {
        "decode_s": stream.decode_seconds,
        "learn_s": t_track - t_learn,
        "track_s": t_post - t_track,
        "post_s": t_end - t_post,
        "total_s": t_end - t_start,
        "decode_fps": n_dec / stream.decode_seconds if stream.decode_seconds > 0 else None,
        "tracking_fps": n_dec / (t_end - t_start),
        # the tracking thread's own CPU time per phase (wall time minus waiting, and a
        # figure that does not grow with other processes' load)
        "cpu_learn_s": c_track - c_learn,
        "cpu_track_s": c_post - c_track,
        "cpu_post_s": c_end - c_post,
    }
    return result


_Fitted = dict[int, tuple[float, float, float, float, bool]]


def _recover_glare(tr: _Tracker, recs: dict[int, Measurement | None], slots: np.ndarray,
                   quality: np.ndarray, off: float, max_gap: int, affected: np.ndarray
                   ) -> tuple[_Fitted, dict]:  # fmt: skip
    """Template fits of the frames whose head may be compromised (see :mod:`.template`).

    Candidates are the frames with kept fit pixels that are flagged ``reflection``, or
    ``ok`` with ``fit_refine_ok`` and ``affected`` (by the trial's references: glare, a
    washed-out ring or a head window half-way off its tolerance, or an odd blob area);
    nothing is built or calibrated when there is none.  Each is
    fitted with the censored fit from two starts -- the motion prediction (the head pose
    interpolated between the nearest frames with a trusted pose within ``max_gap``,
    extrapolated at constant velocity from one side) and the frame's own measurement
    -- and the fit with the smaller residual counts.  It is well-determined when most of
    the template's outline and of its nose is seen, its residual and pose covariance
    are like those of clean frames fitted the same way (this trial's own calibration
    frames), and it stays within 3 cm / 10 deg of its start.  Trusted poses are the
    unaffected ``ok`` frames' measurements and, after each pass over the candidates,
    the well-determined fits (a stretch longer than ``max_gap`` is reached from both
    ends; every fit is still judged on its own pixels).  A well-determined fit of a
    ``reflection`` frame makes it ``ok`` (``pose_fit`` 1), of an ``ok`` frame replaces
    its pose (``pose_fit`` 2); an ``ok`` frame whose fit is not well-determined but
    lands more than ``fit_disagree_mm`` from its measurement is flagged ``reflection``.
    Last, a ``reflection`` frame whose clean fit agrees with the motion of trusted frames
    on both sides (:func:`_motion_gate`) is recovered too (``pose_fit`` 1; listed in the
    summary's ``motion_gated``), and so is one further from them whose position along
    its axis agrees with their motion (:func:`_stretch_gate`; ``stretch_gated``).
    ``quality`` is updated in place; returns
    ``{frame: (cx, cy, ux, uy, used)}`` and the extra columns.
    """
    opts = tr.opts
    n = len(quality)
    info: dict[str, Any] = {c: np.full(n, np.nan) for c in
                            ("fit_x0", "fit_y0", "fit_resid", "fit_std_m", "fit_cover")}
    info["pose_fit"] = np.zeros(n, dtype=int)
    out: _Fitted = {}
    kept = [int(i) for i in slots if recs[i] is not None and recs[i].fit_px is not None]
    pending = {i: recs[i].fit_px for i in kept}
    for i in kept:
        recs[i].fit_px = None
    # a frame kept to teach or calibrate the template may be flagged (or affected) by
    # the trial's references, which differ from the running ones: its pixels are here
    for slot, m, px in tr.template_frames + tr.calib:
        if recs.get(slot) is m:
            pending.setdefault(int(slot), px)
    cand = sorted(i for i in pending if quality[i] == QUALITY_REFLECTION
                  or (opts.fit_refine_ok and quality[i] == QUALITY_OK and affected[i]))
    summ: dict[str, Any] = {"template_frames": 0, "candidates": len(cand), "recovered": 0,
                            "refined": 0, "calibrated": False, "motion_gated": []}
    info["summary"] = summ
    template_frames, calib_frames = tr.template_frames, tr.calib
    tr.template_frames, tr.calib = [], []
    if not cand:
        # a clean trial pays nothing for the recovery (the template and its calibration
        # fits cost 0.7 s at 1280x1024 with the former scipy fit)
        return out, info
    use = [(slot, m, px) for slot, m, px in template_frames
           if recs.get(slot) is m and quality[slot] == QUALITY_OK]
    spec = tr.spec
    # the fits made while tracking count when the template is the one built here: from
    # exactly these frames (the trial's flags may have dropped one)
    reuse = spec.matches([(slot, m) for slot, m, _ in use])
    if reuse:
        template = spec.template
    else:
        template = HeadTemplate(tr.geo.mpp)
        for _slot, m, px in use:
            template.add(px(), m.cx, m.cy, m.ux, m.uy)
    calib = [(m, px()) for slot, m, px in calib_frames
             if recs.get(slot) is m and quality[slot] == QUALITY_OK]
    summ.update(template_frames=template.n_frames, calibrated=True)
    if not template.ready or len(calib) < 8:
        return out, info
    censored = _censored_fit(opts)

    def fit(px: FitPixels, start: tuple[float, float, float, float]) -> HeadFit:
        f = spec.get(px, start) if reuse else None
        return censored(template, px, start) if f is None else f

    # The fits are independent within a step (calibration; each pass over the
    # candidates): they run on two threads (the fit's kernels release the GIL; the
    # reader has finished, its core is free), in order, so the results are the same.
    pmap = _parallel_map(len(calib) + len(cand))
    template.build()  # not lazily inside the threads

    # calibration: clean frames, started 4 mm / 1 deg off their measured pose
    cal = []

    def fit_clean(item: tuple[Measurement, FitPixels]) -> HeadFit:
        m, px = item
        return fit(px, calibration_start(m))

    for (m, _), f in zip(calib, pmap(fit_clean, calib), strict=True):
        if f.success:
            cal.append((f.resid, f.std_m, f.std_rad, math.hypot(f.cx - m.cx, f.cy - m.cy)))
    summ["calibration_frames"] = len(cal)
    if len(cal) < 8:
        return out, info
    ca = np.array(cal)
    q90 = [float(v) for v in np.quantile(ca[:, :3], 0.9, axis=0)]
    resid_max = opts.fit_resid_factor * q90[0]
    std_max = opts.fit_std_factor * q90[1]
    rad_max = opts.fit_std_factor * q90[2]
    agree = float(np.median(ca[:, 3]))
    summ.update(resid_max=resid_max, std_max_m=std_max, std_max_rad=rad_max,
                clean_fit_vs_measured_m=agree)
    if agree > opts.fit_agree_mm * 1e-3:
        # the template does not reproduce the clean frames' poses (learned from frames
        # that were not the robot's head, or too few): no recovery in this trial
        summ["disabled"] = f"clean frames' fits are {agree * 1e3:.1f} mm off their poses"
        return out, info
    pixels = {i: pending[i]() for i in cand}
    # trusted poses (cx, cy, theta): unaffected ok frames, then well-determined fits
    trusted: dict[int, tuple[float, float, float]] = {
        int(i): (recs[i].cx, recs[i].cy, math.atan2(recs[i].uy, recs[i].ux))
        for i in slots if quality[i] == QUALITY_OK and not affected[i]}
    cos10 = math.cos(math.radians(10))
    mpp = tr.geo.mpp
    done: dict[int, HeadFit] = {}
    last: dict[int, HeadFit] = {}
    tried: dict[int, tuple[float, float, float] | None] = {}

    def fit_candidate(job: tuple[int, list[tuple[float, float, float]], FitPixels]
                      ) -> tuple[HeadFit, tuple[float, float, float]] | None:  # fmt: skip
        # the best of the fits of the frame's pixels ``px`` from ``starts``
        i, starts, px = job
        r = recs[i]
        th_m = math.atan2(r.uy, r.ux)
        best: tuple[HeadFit, tuple[float, float, float]] | None = None
        for st in starts:
            # heading sign: the measured one (continuity carried it)
            th = st[2] + (math.pi if math.cos(st[2] - th_m) < 0 else 0.0)
            if best is not None and _same_pose(
                    (st[0], st[1], th),
                    (best[0].cx, best[0].cy, math.atan2(best[0].uy, best[0].ux)), mpp):
                continue  # it starts where the last fit converged
            f = fit(px, candidate_start(st, r))
            if f.success and (best is None or f.resid < best[0].resid):
                best = (f, (st[0], st[1], th))
        return best

    for _pass in range(3):
        keys = np.array(sorted(trusted), dtype=int)
        new: dict[int, HeadFit] = {}
        jobs: list[tuple[int, list[tuple[float, float, float]], FitPixels]] = []
        for i in cand:
            if i in done:
                continue
            r = recs[i]
            pred = _predict(trusted, keys, i, max_gap)
            if i in tried:
                # refitted only when new trusted neighbours moved its prediction
                old = tried[i]
                if pred is None or (old is not None and _same_pose(pred, old, mpp)):
                    continue
                starts = [pred]
            else:
                own = (r.cx, r.cy, math.atan2(r.uy, r.ux))
                starts = [own] if pred is None else [pred, own]
            tried[i] = pred
            jobs.append((i, starts, pixels[i]))
        for (i, _, _), best in zip(jobs, pmap(fit_candidate, jobs), strict=True):
            if best is None:
                continue
            f, st = best
            last[i] = f
            info["fit_x0"][i] = f.cx + off * f.ux
            info["fit_y0"][i] = f.cy + off * f.uy
            info["fit_resid"][i], info["fit_std_m"][i], info["fit_cover"][i] = (
                f.resid, f.std_m, f.cover)
            near = (math.hypot(f.cx - st[0], f.cy - st[1]) < 0.03
                    and math.cos(math.atan2(f.uy, f.ux) - st[2]) > cos10)
            well = (f.cover >= opts.fit_cover_min and f.cover_nose >= opts.fit_nose_cover_min
                    and f.resid <= resid_max and f.std_m <= std_max and f.std_rad <= rad_max
                    and near)  # fmt: skip
            if not well and opts.fit_low_cover_min <= f.cover < opts.fit_cover_min:
                k, ks = opts.fit_low_cover_factor, opts.fit_low_cover_std_factor
                well = (f.cover_nose >= opts.fit_nose_cover_min and near
                        and f.resid <= k * q90[0] and f.std_m <= ks * q90[1]
                        and f.std_rad <= ks * q90[2])  # fmt: skip
            if well:
                new[i] = f
        if not new:
            break
        done.update(new)
        for i, f in new.items():
            trusted[i] = (f.cx, f.cy, math.atan2(f.uy, f.ux))
    # an ok frame touched by glare whose fit, though not well-determined, lands far
    # from its measured pose: the measurement is contradicted, the frame is flagged
    summ["contradicted"] = 0
    for i, f in last.items():
        r = recs[i]
        if (i not in done and quality[i] == QUALITY_OK
                and math.hypot(f.cx - r.cx, f.cy - r.cy) > opts.fit_disagree_mm * 1e-3):
            quality[i] = QUALITY_REFLECTION
            summ["contradicted"] += 1
    # flagged frames whose fit is clean but not well-determined on its own (the nose
    # hidden): accepted when it agrees with the motion of trusted frames on both sides
    k = opts.fit_motion_fit_factor
    span = max(2, int(round(opts.fit_motion_span_s * tr.fps)))

    def gates(fits: dict[int, HeadFit]) -> tuple[dict[int, HeadFit], dict[int, HeadFit]]:
        # the clean ``fits`` the motion gate accepts, and of the others those the stretch
        # gate accepts: longer stretches (the nose under glare for up to half a second),
        # the along-axis position alone against the motion of trusted frames around
        clean = {i: f for i, f in fits.items() if f.resid <= k * resid_max
                 and f.std_m <= k * std_max and f.std_rad <= k * rad_max}
        moved = _motion_gate(trusted, {i: f for i, f in clean.items()
                                       if f.cover >= opts.fit_motion_cover_min}, span,
                             opts.fit_motion_along_mm * 1e-3, opts.fit_motion_lat_mm * 1e-3,
                             math.radians(opts.fit_motion_deg),
                             tol_reference=opts.fit_motion_reference_mm * 1e-3)  # fmt: skip
        stretched = _stretch_gate(trusted, {i: f for i, f in clean.items() if i not in moved
                                            and f.cover >= opts.fit_stretch_cover_min},
                                  min_gap=span, max_gap=int(opts.fit_stretch_max_s * tr.fps),
                                  tol=opts.fit_stretch_along_mm * 1e-3)  # fmt: skip
        return moved, stretched

    moved, stretched = gates({i: f for i, f in last.items()
                              if i not in done and quality[i] == QUALITY_REFLECTION})
    done.update(moved)
    done.update(stretched)
    summ["motion_gated"] = sorted(int(i) for i in moved)
    summ["stretch_gated"] = sorted(int(i) for i in stretched)
    # last resort: the frames still flagged, refitted with the fish-like pixels off the
    # blob as bounds, then also the pixels next to them, then also those next to
    # washed-out pixels (FitPixels.relax: the less relaxed first, for the more bounds the
    # less the fit is determined), accepted by the same two gates on the same terms only
    keys = np.array(sorted(trusted), dtype=int)
    summ.update(relaxed_fits=0, relaxed_gated=[])
    for level in (1, 2, 3):
        jobs = []
        for i in cand:
            px = (pixels[i].relax(level)
                  if i not in done and quality[i] == QUALITY_REFLECTION else None)  # fmt: skip
            if px is not None:
                r = recs[i]
                pred = _predict(trusted, keys, i, max_gap)
                own = (r.cx, r.cy, math.atan2(r.uy, r.ux))
                jobs.append((i, [own] if pred is None else [pred, own], px))
        summ["relaxed_fits"] += len(jobs)
        moved, stretched = gates({i: best[0] for (i, _, _), best
                                  in zip(jobs, pmap(fit_candidate, jobs), strict=True)
                                  if best is not None})  # fmt: skip
        gated = moved | stretched
        done.update(gated)
        summ["relaxed_gated"] = sorted(summ["relaxed_gated"] + [int(i) for i in gated])
    summ.update(fits_while_tracking=spec.computed, fits_reused=spec.reused)
    for i, f in done.items():
        out[i] = (f.cx, f.cy, f.ux, f.uy, True)
        if quality[i] == QUALITY_REFLECTION:
            quality[i] = QUALITY_OK
            info["pose_fit"][i] = 1
            summ["recovered"] += 1
        else:
            info["pose_fit"][i] = 2
            summ["refined"] += 1
    return out, info


def _max_gap(opts: TrackOptions, fps: float) -> int:
    """``max_gap_s`` in frames (at least one)."""
    return max(1, int(round(opts.max_gap_s * fps)))


def _censored_fit(opts: TrackOptions) -> Callable[[HeadTemplate, FitPixels, tuple], HeadFit]:
    """The recovery's template fit with the options' censoring."""

    def fit(template: HeadTemplate, px: FitPixels, start: tuple) -> HeadFit:
        return template.fit_censored(px, start, outlier=opts.fit_censor_outlier,
                                     rim_px=opts.fit_censor_rim_px)  # fmt: skip

    return fit


def _parallel_map(n_jobs: int) -> Callable:
    """``map`` over two threads (results in order) for ``n_jobs`` >= 8, else serial.

    For the template fits after tracking: their numba kernels release the GIL, and by
    then the reader thread has finished, so its core is free.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    if n_jobs < 8 or cores < 2:
        return lambda fn, items: [fn(x) for x in items]

    def pmap(fn, items):
        items = list(items)
        if len(items) < 8:
            return [fn(x) for x in items]
        with ThreadPoolExecutor(max_workers=2) as ex:
            return list(ex.map(fn, items))

    return pmap


def _same_pose(p: tuple[float, float, float], q: tuple[float, float, float],
               mpp: float) -> bool:  # fmt: skip
    """Two (cx, cy, theta) poses within a work pixel and a degree of each other."""
    return (math.hypot(p[0] - q[0], p[1] - q[1]) < mpp
            and math.cos(p[2] - q[2]) > math.cos(math.radians(1.0)))  # fmt: skip


def _predict(trusted: dict[int, tuple[float, float, float]], keys: np.ndarray, i: int,
             max_gap: int) -> tuple[float, float, float] | None:  # fmt: skip
    """Head pose (cx, cy, theta) of frame ``i`` from the trusted poses around it.

    Linear interpolation between the nearest trusted frames before and after (both
    within ``max_gap``); else constant-velocity extrapolation from the two nearest on
    one side (within ``max_gap``; the nearest alone when its neighbour is missing);
    None when no trusted frame is that close.
    """
    k = int(np.searchsorted(keys, i))
    b = int(keys[k - 1]) if k > 0 and i - keys[k - 1] <= max_gap else None
    a = int(keys[k]) if k < keys.size and keys[k] - i <= max_gap else None
    if b is not None and a is not None:
        p, q = trusted[b], trusted[a]
        w = (i - b) / (a - b)
        return (*_on_line(trusted, b, a, i),
                p[2] + w * math.remainder(q[2] - p[2], 2 * math.pi))  # fmt: skip
    for j, j2 in ((b, None if b is None else b - 1), (a, None if a is None else a + 1)):
        if j is None:
            continue
        if j2 is not None and j2 in trusted:
            return (*_on_line(trusted, j, j2, i), trusted[j][2])
        return trusted[j]
    return None


def _motion_gate(reference: dict[int, tuple[float, float, float]], fits: dict[int, HeadFit],
                 span: int, tol_along: float, tol_lat: float, tol_rad: float, *,
                 tol_reference: float) -> dict[int, HeadFit]:  # fmt: skip
    """The ``fits`` (window-centroid poses) that agree with the motion of their neighbours.

    Why: when the nose is hidden (a washed-out hotspot or a dark floor line next to it)
    a fit still fixes the lateral position and the heading from the flanks, but may
    slide along the axis (on the default 48 trials the flagged frames' fits that were
    not well-determined were 0.3-63 mm off, nearly all of it along the axis) while its
    residual and covariance look like a clean fit's.  The robot swims smoothly, so a fit
    is accepted when its position along and across the predicted heading and its heading
    are within ``tol_along``, ``tol_lat``, ``tol_rad`` of :func:`_predict_motion` from the
    ``reference`` poses (trusted frames: unaffected ``ok`` frames, well-determined fits)
    on *both* sides, the nearest two at most ``span`` frames apart, neither of them
    further than ``tol_reference`` from the motion of its own neighbours
    (:func:`_doubtful_reference`).
    Accepted fits do not become references: neighbouring fits share their bias (two
    adjacent fits 2.7 and 3.0 mm behind the truth agreed with each other to 0.5 mm), so
    a chain would carry it into a long stretch.  The prediction only gates: the pose
    written is the fit's, from the frame's own pixels.
    """
    out: dict[int, HeadFit] = {}
    for i in sorted(fits):
        p = _predict_motion(reference, i, span)
        if p is None or _doubtful_reference(reference, i, span, tol_reference):
            continue
        f = fits[i]
        c, s = math.cos(p[2]), math.sin(p[2])
        dx, dy = f.cx - p[0], f.cy - p[1]
        dth = math.remainder(math.atan2(f.uy, f.ux) - p[2], 2 * math.pi)
        if (abs(dx * c + dy * s) <= tol_along and abs(-dx * s + dy * c) <= tol_lat
                and abs(dth) <= tol_rad):  # fmt: skip
            out[i] = f
    return out


def _stretch_gate(reference: dict[int, tuple[float, float, float]],
                  fits: dict[int, HeadFit], *, min_gap: int, max_gap: int, tol: float
                  ) -> dict[int, HeadFit]:  # fmt: skip
    """The ``fits`` inside a stretch without trusted frames whose position along their
    own axis agrees with the motion of the trusted frames around the stretch.

    Why: under a glitter of glare the nose may stay hidden for half a second; the fits
    there (pixels next to glare bounded) fix the lateral position and the heading from
    the flanks and are mostly within 3 mm along the axis, but a few slide by 1-7 cm
    (JN3_w18_xi70 498-501), and :func:`_motion_gate` sees no trusted frame near enough.
    Across such a gap a straight line (least squares, in time) through the two nearest
    trusted frames on each side predicts the position along the axis to 3.7-4.8 mm
    (99th percentile, default trials' truth with 1 mm of noise on the trusted poses, 5-15
    frames between them at 30 fps); a quadratic, as for short gaps, to 5-13 mm, and the
    lateral position is off by 10 mm and more beyond 9 frames (the sway at the tail-beat
    frequency).  So only the position along the fit's axis is checked, within ``tol``,
    for up to ``max_gap`` frames between the trusted frames; lateral position and
    heading are the fit's own.  Gaps of up to ``min_gap`` frames are the motion gate's
    (a fit it refused there is not taken with the wider tolerance).  As in
    :func:`_motion_gate` accepted fits are not references, and the pose written is the
    fit's.
    """
    out: dict[int, HeadFit] = {}
    keys = np.array(sorted(reference), dtype=int)
    for i in sorted(fits):
        k = int(np.searchsorted(keys, i))
        if k == 0 or k >= keys.size:
            continue  # trusted frames on both sides, or nothing
        b, a = int(keys[k - 1]), int(keys[k])
        if not min_gap < a - b <= max_gap:
            continue
        js = [int(j) for j in keys[max(0, k - 2):k] if b - j <= 3]
        js += [int(j) for j in keys[k:k + 2] if j - a <= 3]
        t = np.array(js, dtype=float) - i
        P = np.array([reference[j][:2] for j in js])
        coef = np.linalg.lstsq(np.vander(t, 2), P, rcond=None)[0]
        px, py = coef[-1]
        f = fits[i]
        if abs((f.cx - px) * f.ux + (f.cy - py) * f.uy) <= tol:
            out[i] = f
    return out


def _nearest_trusted(trusted: dict[int, tuple[float, float, float]], i: int, span: int
                     ) -> tuple[list[int], list[int]]:  # fmt: skip
    """The (at most) two nearest trusted frames before and after frame ``i``, nearest
    first, within ``span + 2`` frames of it: the frames :func:`_predict_motion` and
    :func:`_doubtful_reference` look at."""
    before = [j for j in range(i - 1, i - span - 3, -1) if j in trusted][:2]
    after = [j for j in range(i + 1, i + span + 3) if j in trusted][:2]
    return before, after


def _on_line(trusted: dict[int, tuple[float, float, float]], j0: int, j1: int, i: int
             ) -> tuple[float, float]:  # fmt: skip
    """Position (cx, cy) at frame ``i`` on the line in time through trusted frames ``j0``
    and ``j1``."""
    w = (i - j0) / (j1 - j0)
    p, q = trusted[j0], trusted[j1]
    return p[0] + w * (q[0] - p[0]), p[1] + w * (q[1] - p[1])


def _doubtful_reference(trusted: dict[int, tuple[float, float, float]], i: int, span: int,
                        tol: float) -> bool:  # fmt: skip
    """Whether a trusted frame that :func:`_predict_motion` leans on for frame ``i`` --
    the nearest before or after -- itself disagrees with the motion: it lies more than
    ``tol`` along its heading from the line between the nearest trusted frame on the
    other side of ``i`` and its own next trusted neighbour beyond it (a frame without
    such a neighbour is not judged).

    Why: a fit taken as well-determined can still be off (seed-3 tank, JN1_w20_xi70 405:
    17 mm behind the truth while 402 and 408 were within 0.6 mm), and a prediction
    through it accepted fits 6-11 mm off (406, 407) and refused good ones (403, 404:
    2.5 and 0.7 mm).  A reference that far off the motion of its own neighbours does not
    vouch for another frame; ``tol`` is wider than the gate's own tolerance (gross
    errors only, see ``fit_motion_reference_mm``).
    """
    before, after = _nearest_trusted(trusted, i, span)
    if not before or not after:
        return False
    for j, far, near in ((before[0], before[1:], after[0]), (after[0], after[1:], before[0])):
        if not far:
            continue
        lx, ly = _on_line(trusted, far[0], near, j)
        th = trusted[j][2]
        if abs((trusted[j][0] - lx) * math.cos(th) + (trusted[j][1] - ly) * math.sin(th)) > tol:
            return True
    return False


def _predict_motion(trusted: dict[int, tuple[float, float, float]], i: int, span: int
                    ) -> tuple[float, float, float] | None:  # fmt: skip
    """Pose (cx, cy, theta) of frame ``i`` from the trusted frames around it; None unless
    there is one on each side (within ``span + 2`` frames of ``i``) and the nearest two
    are at most ``span`` frames apart.

    Heading and lateral position: a quadratic in time (least squares) through the two
    nearest trusted frames on each side (a line through two).  Position along that
    heading: the line between the nearest trusted frame before and the nearest after.
    Why both: measured on the ``ok`` frames of the default and the seed-1, -2 and -3
    folders (185021 cases, each frame predicted from the others across gaps of 1/1 to
    3/1 frames before / after), the line predicts the along-axis position as well in
    rms and better in the tail in every gap configuration: 99th percentiles 2.0-2.8 mm
    against the quadratic's 2.2-3.0 mm, and 2.6-3.3 against 2.8-3.8 mm at frames
    touched by glare, where more than 3.1 mm off were 0.84 % of the cases against
    1.35 %.  A quadratic through two frames on each side bends through a dip that the
    nearest two share (JN3_w22_xi10 450 and 453 2.7 and 2.5 mm behind the truth next to
    a hotspot, 449 and 454 within 0.7 mm: 451 predicted 3.9 mm behind).  Across the
    axis the quadratic follows the sway at the tail-beat frequency that a line misses
    (rms 0.2-0.5 mm against 0.4-1.6 mm).
    Two-sided only: extrapolated along-axis positions were off the truth by 2.0
    and 6.5 mm (rms, 99th percentile) one frame ahead, interpolated ones by 1.3 and
    3.4 mm with neighbours one frame away (10 default trials).
    """
    before, after = _nearest_trusted(trusted, i, span)
    if not before or not after or after[0] - before[0] > span:
        return None
    js = np.array(sorted(before + after), dtype=float)
    P = np.array([trusted[int(j)] for j in js])
    P[:, 2] = P[0, 2] + np.unwrap(P[:, 2] - P[0, 2])
    deg = 2 if js.size >= 3 else 1
    A = np.vander(js - i, deg + 1)
    coef = np.linalg.lstsq(A, P, rcond=None)[0]
    cx, cy, th = (float(v) for v in coef[-1])
    # along the predicted heading, the line between the nearest frames on either side
    lx, ly = _on_line(trusted, before[0], after[0], i)
    c, s = math.cos(th), math.sin(th)
    d = (lx - cx) * c + (ly - cy) * s
    return cx + d * c, cy + d * s, th


def _refind_lost(tr: _Tracker, path: Path, recs: dict[int, Measurement | None],
                 fps: float) -> list[int]:  # fmt: skip
    """Search the lost frames between tracked neighbours again; the slots found.

    Why: a frame is lost when the fish's blob keeps touching the edge of its region of
    interest (a dark floor line or the tail joined to it; on the default 48 trials one
    frame, between frames tracked 1 and 2 frames away) and the global search finds
    nothing either.  A lost frame whose nearest tracked frames on both sides are within
    ``refind_gap_s`` is decoded again and measured in the union of their boxes grown by
    ``refind_margin_m``, seeded by their interpolated position and the earlier one's
    heading, with the tracker's silhouette and, failing that, its stricter one (the
    frame's own pixels; the seeds only choose the blob).  The measurement keeps its
    fit pixels; the caller flags it ``reflection`` (recovered only by its head-template
    fit).
    """
    opts = tr.opts
    gap = max(1, int(round(opts.refind_gap_s * fps)))
    todo: dict[int, tuple[Measurement, Measurement, float]] = {}
    for i, r in recs.items():
        if r is not None:
            continue
        b = next((j for j in range(i - 1, i - gap - 1, -1) if recs.get(j) is not None), None)
        a = next((j for j in range(i + 1, i + gap + 1) if recs.get(j) is not None), None)
        if b is None or a is None:
            continue
        rb, ra = recs[b], recs[a]
        assert rb is not None and ra is not None
        if rb.ux * ra.ux + rb.uy * ra.uy < 0.0:
            continue  # the heading flips between them: no seed
        todo[int(i)] = (rb, ra, (i - b) / (a - b))
    if not todo:
        return []
    done: list[int] = []
    margin = opts.refind_margin_m / tr.geo.mpp
    for slot, raw in _decoded_slots(tr, path, todo):
        rb, ra, w = todo[slot]
        box = (min(rb.bbox[0], ra.bbox[0]), min(rb.bbox[1], ra.bbox[1]),
               max(rb.bbox[2], ra.bbox[2]), max(rb.bbox[3], ra.bbox[3]))  # fmt: skip
        roi = _expand(box, margin, tr.W, tr.H)
        pred = (rb.centroid_px[0] + w * (ra.centroid_px[0] - rb.centroid_px[0]),
                rb.centroid_px[1] + w * (ra.centroid_px[1] - rb.centroid_px[1]))
        pc = (rb.cx + w * (ra.cx - rb.cx), rb.cy + w * (ra.cy - rb.cy))
        frame = _work(raw, tr.bin)
        m = tr._measure(frame, roi, pred, (rb.ux, rb.uy), True, pc)
        if m is None:
            m, _ = measure_frame(frame, roi, tr.bg, tr._strict_app(), tr.X, tr.Y,
                                 tr.geo, area=tr.area, prior_px=pred,
                                 prior_u=(rb.ux, rb.uy), prior_c=pc,
                                 ref_area_px=tr.ref_area, nose_offset_m=tr.nose_est,
                                 keep_contour=True, sat_level=opts.sat_level)  # fmt: skip
        if m is not None:
            tr.keep_refound(m)
            recs[slot] = m
            done.append(slot)
    return done


def _track_back(tr: _Tracker, path: Path, recs: dict[int, Measurement | None],
                fps: float) -> list[int]:  # fmt: skip
    """Track runs of lost frames backwards from the tracked frame after them; the slots
    found.

    Why: going forwards, the tracker loses the fish while its body is under a blown-out
    glare patch and finds it again only when the whole blob is back in view; the head
    came out in front of the patch frames earlier.  Each lost run of at most
    ``backtrack_max_s`` whose next frame is tracked is decoded again (kept as BGR
    frames) and measured from its end backwards, each frame in the previous one's box
    grown as while tracking, seeded by its position and heading, until a frame gives
    nothing.  The measurements keep their fit pixels; the caller flags them
    ``reflection`` (recovered only by their head-template fit).
    """
    opts = tr.opts
    max_run = int(round(opts.backtrack_max_s * fps))
    if max_run < 1:
        return []
    # [a, b): lost frames, b tracked
    runs = [(a, last + 1) for a, last in _runs_of([i for i, r in recs.items() if r is None])
            if last + 1 - a <= max_run and recs.get(last + 1) is not None]
    if not runs:
        return []
    want = {i for a, b in runs for i in range(a, b)}
    frames: dict[int, np.ndarray] = {}
    for slot, raw in _decoded_slots(tr, path, want):
        frames[slot] = raw.full() if isinstance(raw, YuvFrame) else np.array(raw)
    done: list[int] = []
    for a, b in runs:
        prev = recs[b]
        assert prev is not None
        for i in range(b - 1, a - 1, -1):
            if i not in frames:
                break
            roi = _expand(prev.bbox, tr.roi_margin, tr.W, tr.H)
            m = tr._measure(_work(frames.pop(i), tr.bin), roi, prev.centroid_px,
                            (prev.ux, prev.uy), True, (prev.cx, prev.cy))  # fmt: skip
            if m is None:
                break
            tr.keep_refound(m)
            recs[i] = m
            done.append(i)
            prev = m
        for i in range(a, b):
            frames.pop(i, None)
    return done


def reset_peak_rss() -> None:
    """Start this process's memory high-water mark afresh (Linux; elsewhere nothing).

    So :func:`peak_rss_mb` reports one trial's own peak when several are tracked in one
    process (the folder CLI), not the largest so far.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process, MB (None where not reported).

    Linux: ``VmHWM`` of ``/proc/self/status``, since the last :func:`reset_peak_rss`.
    ``getrusage``'s high-water mark is not used there: a process started by a larger
    one (``subprocess`` from the bench) inherits its parent's size as a floor (the
    hard variant's trials read 0.97 GB for a 0.43 GB peak, measured).  Elsewhere the
    ``getrusage`` figure, an upper bound.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource
    except ImportError:  # pragma: no cover - not on POSIX
        return None
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes
    return float(kb) / (1024.0**2 if sys.platform == "darwin" else 1024.0)


def _finish(tr: _Tracker, stream: FrameStream, recs: dict[int, Measurement | None],
            fps: float, warnings: list[str], events: list[dict]) -> TrackResult:  # fmt: skip
    """Per-trial calibration, head-tail report, flags and the output table."""
    opts = tr.opts
    n = stream.n_slots
    warnings = warnings + list(stream.problems)
    refound = set(_refind_lost(tr, stream.path, recs, fps))
    refound |= set(_track_back(tr, stream.path, recs, fps))
    slots = np.array(sorted(i for i, r in recs.items() if r is not None), dtype=int)
    if slots.size == 0:
        raise PipelineError(
            f"{stream.path}: fish never found in any frame (learned contrast "
            f"{tr.app.snr:.1f} floor sigmas); check the video and its sidecar"
        )
    max_gap = _max_gap(opts, fps)
    # ---- head-tail report per segment: body shape (skew) and swimming direction --------
    seg_info = []
    for ev in events:
        a, b = ev["frames"]
        warnings.append(
            f"head-tail: frames {a}-{b} were tracked tail-first (continuity alone); the body "
            f"shape says otherwise: re-measured with the head at the other end"
        )
    for seg in _segments(slots, max_gap):
        sk = np.array([recs[i].skew for i in seg])
        shape_vote = float(np.median(sk))
        c = np.array([[recs[i].cx, recs[i].cy] for i in seg])
        u = np.array([[recs[i].ux, recs[i].uy] for i in seg])
        motion = float(np.sum(np.diff(c, axis=0) * u[1:])) if len(seg) > 1 else 0.0
        path = float(np.sum(np.hypot(*np.diff(c, axis=0).T))) if len(seg) > 1 else 0.0
        # the robot swims head first: net displacement along the heading > 0
        motion_vote = motion / path if path > 0.05 else 0.0
        seg_info.append({"frames": [int(seg[0]), int(seg[-1])], "shape": shape_vote,
                         "motion": motion_vote})  # fmt: skip
        if shape_vote < -0.05 or motion_vote < -0.3:
            warnings.append(
                f"head-tail: frames {seg[0]}-{seg[-1]}: body shape ({shape_vote:+.2f}) and "
                f"swimming direction ({motion_vote:+.2f}) disagree; the heading follows the "
                f"body shape, check these frames"
            )
    # ---- per-trial nose calibration -----------------------------------------------------
    # the trial's references come from the frames the tracker measured itself
    own = [i for i in slots if i not in refound]
    areas = np.array([recs[i].area_px for i in own])
    ref_area = float(np.median(areas))
    ok_geom = [i for i in own if recs[i].glare_frac <= opts.reflection_glare_frac
               and opts.area_tolerance[0] <= recs[i].area_px / ref_area <= opts.area_tolerance[1]
               and not recs[i].touches_frame]  # fmt: skip
    pool = ok_geom if len(ok_geom) >= 3 else own
    ns = np.concatenate([recs[i].nose_s for i in pool])
    nt = np.concatenate([recs[i].nose_t for i in pool])
    na = np.concatenate([recs[i].nose_a for i in pool])
    d_nose = nose_offset(ns, nt, na, tr.geo.mpp)
    if not math.isfinite(d_nose):
        d_nose = 0.153  # the virtual tank's robot: window centroid ~0.153 m behind the nose
        warnings.append("nose offset could not be calibrated; a nominal 0.153 m is used")
    off = d_nose - tr.head_cm
    # ---- table --------------------------------------------------------------------------
    cols = {c: np.full(n, np.nan) for c in ("x0", "y0", "theta0", "xt", "yt", "u0", "v0",
                                            "ut", "vt", "area_px", "contrast", "score",
                                            "glare_frac", "front_m", "win_width_m",
                                            "win_area_m2", "washed_frac")}  # fmt: skip
    n_blobs = np.zeros(n, dtype=int)
    quality = np.array([QUALITY_LOST] * n, dtype=object)
    affected = np.zeros(n, dtype=bool)  # the head may be compromised (template fit)
    lo_a, hi_a = opts.area_tolerance
    # the rigid head window's shape: the trial's median over frames in clear view
    clear = [i for i in own if recs[i].glare_frac <= opts.reflection_glare_frac
             and recs[i].washed_frac <= opts.washed_frac and not recs[i].touches_frame]
    pool_w = clear if len(clear) >= 10 else own
    (win_a, win_w), (tol_a, tol_w) = _window_reference(
        np.array([[recs[i].win_area_m2, recs[i].win_width_m] for i in pool_w]), opts)
    for i in slots:
        r = recs[i]
        cols["x0"][i] = r.cx + off * r.ux
        cols["y0"][i] = r.cy + off * r.uy
        cols["theta0"][i] = math.atan2(r.uy, r.ux)
        cols["xt"][i], cols["yt"][i] = r.tipx, r.tipy
        cols["area_px"][i] = r.area_px * tr.scale**2
        cols["contrast"][i] = r.contrast
        cols["score"][i] = r.skew
        cols["glare_frac"][i] = r.glare_frac
        cols["front_m"][i] = r.front_m
        cols["win_width_m"][i] = r.win_width_m
        cols["win_area_m2"][i] = r.win_area_m2
        cols["washed_frac"][i] = r.washed_frac
        n_blobs[i] = r.n_blobs
        ratio = r.area_px / ref_area
        # a head window unlike the rigid head (NaN compares False: not flagged here)
        dev = max(abs(r.win_area_m2 / win_a - 1.0) / tol_a,
                  abs(r.win_width_m / win_w - 1.0) / tol_w)
        misshapen = dev > 1.0
        at_wall = r.touches_frame or r.wall_dist < opts.wall_margin_m
        # Glare on the head's outline or a washed-out ring next to it: the outline may
        # be wrong there.  Flagged when the head window also looks off (by half its
        # tolerance) or when much of the ring is affected; a little glare next to a
        # head window of the rigid head's shape leaves the pose intact (measured on the
        # virtual tank: half of such frames were within 2 mm).
        affected[i] = (r.glare_frac > 0.5 * opts.reflection_glare_frac
                       or r.washed_frac > 0.5 * opts.washed_frac or not dev <= 0.5
                       or not lo_a <= ratio <= hi_a)  # fmt: skip
        glare = r.glare_frac > opts.reflection_glare_frac
        washed = r.washed_frac > opts.washed_frac
        strong = max(r.glare_frac, r.washed_frac) > opts.glare_strong_frac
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
    fit_cols, fit_info = _recover_glare(tr, recs, slots, quality, off, max_gap, affected)
    tr.spec.clear()
    for i, (cx, cy, ux, uy, used) in fit_cols.items():
        if used:
            cols["x0"][i] = cx + off * ux
            cols["y0"][i] = cy + off * uy
            cols["theta0"][i] = math.atan2(uy, ux)
    outliers = _trajectory_outliers(opts, fps, quality, cols)
    if outliers:
        warnings.append(
            f"frame(s) {', '.join(str(i) for i in list(outliers)[:5])}"
            f"{' ...' if len(outliers) > 5 else ''} lie more than {opts.trajectory_along_mm:g} "
            f"mm along the track from the motion of the ok frames around them: flagged "
            f"reflection"
        )
    # continuous heading within segments (no 2 pi jumps)
    th = cols["theta0"]
    for seg in _segments(slots, n):
        th[seg] = np.unwrap(th[seg])
    have = np.isfinite(cols["x0"])
    if have.any():
        uv = tr.cam.world_to_pixel(np.c_[cols["x0"][have], cols["y0"][have]])
        cols["u0"][have], cols["v0"][have] = uv[:, 0], uv[:, 1]
        tip = have & np.isfinite(cols["xt"])
        uvt = tr.cam.world_to_pixel(np.c_[cols["xt"][tip], cols["yt"][tip]])
        cols["ut"][tip], cols["vt"][tip] = uvt[:, 0], uvt[:, 1]
    # jumps of the heading between consecutive frames: a flip would show here
    dth = np.abs(np.diff(th))
    consecutive = np.isfinite(dth)
    big_turns = np.flatnonzero(consecutive & (dth > math.radians(60)))
    if big_turns.size:
        warnings.append(
            f"heading changes by more than 60 deg between consecutive frames at frame(s) "
            f"{', '.join(str(int(i) + 1) for i in big_turns[:5])}; check for a head-tail swap"
        )
    frame_no = np.arange(n)
    df = pd.DataFrame({
        "t": frame_no / fps, "x0": cols["x0"], "y0": cols["y0"], "theta0": th,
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
        df[c] = fit_info[c]
    df = df[TRACK_COLUMNS + EXTRA_COLUMNS]
    counts = {q: int((df.quality == q).sum()) for q in (QUALITY_OK, QUALITY_LOST, QUALITY_WALL,
                                                        QUALITY_REFLECTION)}  # fmt: skip
    undecoded = int(n - len(recs))
    n_dec = stream.n_decoded
    if counts[QUALITY_LOST] - undecoded > 0.2 * max(1, n_dec):
        n_lost = counts[QUALITY_LOST] - undecoded
        warnings.append(f"fish lost in {n_lost} of {n_dec} decoded frames")
    if opts.overlay_frames is None:
        picks = {int(slots[j]) for j in np.linspace(0, slots.size - 1, 3).round().astype(int)}
    else:
        picks = {int(v) for v in opts.overlay_frames} & {int(v) for v in slots}
    overlays = {}
    for i in sorted(picks):
        r = recs[i]
        if r.contour is None:
            continue
        cm_px = tr.cam.world_to_pixel(np.array([cols["x0"][i], cols["y0"][i]])) / tr.scale
        nose_w = np.array([r.cx + d_nose * r.ux, r.cy + d_nose * r.uy])
        nose_px = tr.cam.world_to_pixel(nose_w) / tr.scale
        win_px = tr.cam.world_to_pixel(np.array([r.cx, r.cy])) / tr.scale
        tip_px = (tr.cam.world_to_pixel(np.array([r.tipx, r.tipy])) / tr.scale
                  if math.isfinite(r.tipx) else None)  # fmt: skip
        overlays[int(i)] = {
            "contour": r.contour.astype(float) * 1.0,
            "cm": cm_px, "nose": nose_px, "window_centroid": win_px, "tip": tip_px,
            "quality": str(quality[i]), "scale": tr.scale,
        }  # fmt: skip
    summary: dict[str, Any] = {
        "trial_id": tr.sidecar.trial_id,
        "video": str(stream.path),
        "frames_total": int(n),
        "frames_decoded": int(n_dec),
        "frames_undecoded": undecoded,
        "header_frames": stream.header_frames,
        "truncated": bool(stream.truncated),
        "fps_used": float(fps),
        "fps_container": stream.container_fps,
        "fps_sidecar": tr.sidecar.fps,
        "frame_size": [stream.width, stream.height],
        "work_scale": tr.scale,
        "quality_counts": counts,
        "lost": counts[QUALITY_LOST],
        "lost_fraction": counts[QUALITY_LOST] / max(1, n),
        "warnings": warnings + tr.warnings,
        "tank_size_m": list(tr.geo.tank_size_m),
        "metres_per_pixel": tr.geo.mpp / tr.scale,
        "swim_depth_m": tr.cam.swim_depth_m,
        "nose_offset_m": d_nose,
        "head_window_cut_m": opts.head_cut_m,
        "median_area_px": ref_area * tr.scale**2,
        "appearance": {
            "contrast_direction_bgr": tr.app.d.tolist(),
            "fish_colour_bgr": tr.app.fish.tolist(),
            "fish_minus_floor_bgr": tr.app.delta.tolist(),
            "contrast_snr": tr.app.snr,
            "shadow_min_ratio": float(tr.app.params[5]),
            "glare_test": bool(tr.app.params[8] > 0.5),
        },
        "background": {
            "samples": int(len(tr.sample_idx)),
            "samples_with_fish": int(tr.n_sample_fish),
            "computed_fraction": tr.bg.computed_fraction,
            "uncertain_px": tr.bg.uncertain_px,
            "lowres_step": tr.step,
        },
        "head_tail": {"segments": seg_info, "corrected": events},
        "glare_recovery": fit_info["summary"],
        "refound_lost": sorted(int(i) for i in refound),
        "trajectory_outliers_mm": outliers,
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(opts).items()},
    }
    if tr.bg.uncertain_px:
        summary["warnings"].append(
            f"{tr.bg.uncertain_px} px of the background were never free of the fish in the "
            f"samples (the fish rested there most of the video); tracking there is less precise"
        )
    return TrackResult(tracks=df, summary=summary, overlays=overlays)


def _trajectory_outliers(opts: TrackOptions, fps: float, quality: np.ndarray,
                         cols: dict[str, np.ndarray]) -> dict[int, float]:  # fmt: skip
    """Flag (in place) the ``ok`` frames far along the track from their neighbours' motion.

    The last check, after every per-frame test and the glare recovery: the head-link
    positions of the ``ok`` frames against a least-median quadratic in time of the other
    ``ok`` frames within ``trajectory_window_s`` (a frame with too few of them: within a
    window reaching its 8th neighbour on each side, up to ``trajectory_max_window_s``,
    the tolerance scaled by the window;
    :func:`~pipeline.vision.trajectory.along_track_residuals`).  Returns ``{frame:
    residual in mm}`` of the frames flagged ``reflection``.
    """
    tol = opts.trajectory_along_mm * 1e-3
    if tol <= 0:
        return {}
    window = opts.trajectory_window_s
    res, used = along_track_residuals(
        np.arange(quality.size) / fps, np.c_[cols["x0"], cols["y0"]], cols["theta0"],
        quality == QUALITY_OK, window_s=window,
        max_window_s=opts.trajectory_max_window_s, inlier_m=tol)  # fmt: skip
    # a window widened across a gap widens the tolerance with it; NaN: not tested
    bad = np.flatnonzero(np.abs(res) > tol * used / window)
    quality[bad] = QUALITY_REFLECTION
    return {int(i): round(float(res[i]) * 1e3, 1) for i in bad}


def summary_line(summary: dict[str, Any]) -> str:
    """One human line: frames, lost, flags."""
    q = summary["quality_counts"]
    return (
        f"{summary['trial_id']}: {summary['frames_decoded']} frames decoded, "
        f"{q['ok']} ok, {q['lost']} lost, {q['wall']} wall, {q['reflection']} reflection "
        f"at {summary['fps_used']:g} fps"
    )


def tracked_columns() -> Sequence[str]:
    """All columns of the tracks table, contract ones first."""
    return TRACK_COLUMNS + EXTRA_COLUMNS
