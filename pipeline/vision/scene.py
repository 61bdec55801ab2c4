"""The video's fixed geometry: work resolution, world maps, robot size in pixels.

:func:`make_scene` computes once per video what every later step looks up: the work
resolution (full or 2x2-binned), each work pixel's world position and area, the body's
link lengths, and the search windows' sizes in pixels.  The body is the trial's
(:func:`pipeline.robot.robot_for_sidecar`): the robot description the sidecar names or
finds beside the videos, the paper's robot by default, or a generic body of the
sidecar's ``body_length_m`` (its "head" and tracked point at the paper robot's
proportions, :class:`pipeline.robot.GenericBody`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import CameraModel
from pipeline.contract import Sidecar
from pipeline.robot import (
    BodySize,
    GenericBody,
    RobotDescription,
    body_size,
    robot_for_sidecar,
)
from pipeline.vision.options import VisionOptions
from pipeline.vision.pose import Geometry
from pipeline.vision.video import YuvFrame

#: bin the work images when the robot is at least this many pixels wide: 18 px binned
#: still resolve its outline to ~0.1 px; at 1280x1024 (23 px) full resolution is needed
#: for 2 mm
BIN_MIN_WIDTH_PX = 36
#: spacing (work pixels) of the grid the world maps are interpolated from: the mapping
#: is smooth, bilinear interpolation of an 8-px grid is exact to ~1e-3 px
WORLD_GRID_PX = 8


@dataclass
class Scene:
    """Per-video constants of the tracking (set once, never changed).

    Attributes
    ----------
    sidecar, fps : the trial's sidecar and the frame rate used.
    cam : calibrated camera model.
    bin : original pixels per work pixel (1 or 2); ``W``, ``H``: work image size.
    geo : pose constants (metres per work pixel, head cut, link lengths, tank size).
    body_length, head_length, head_cm : the body's length, head-link length and the
        tracked point (the head link's centre of mass) behind the nose, m.
    nominal_px : expected silhouette area, work px (only sets search windows).
    body : the body's size and the file that set it (:class:`pipeline.robot.BodySize`).
    step : low-resolution step of the global search and of the background learning.
    X, Y, area : world position (m) and world area (m^2) of every work pixel.
    """

    sidecar: Sidecar
    fps: float
    cam: CameraModel
    bin: int
    W: int
    H: int
    geo: Geometry
    body_length: float
    head_length: float
    head_cm: float
    nominal_px: float
    step: int
    X: np.ndarray
    Y: np.ndarray
    area: np.ndarray
    body: BodySize | None = None
    # the robot description (or generic body) itself: the whole-body fit's outlines
    robot: RobotDescription | GenericBody | None = None

    @property
    def scale(self) -> int:
        """Original pixels per work pixel."""
        return self.bin

    @property
    def roi_margin(self) -> float:
        """Margin (work pixels) by which the last box is grown into the next ROI."""
        return max(5.0, 0.04 / self.geo.mpp)


#: the body length (m) the options' metre values were tuned for (the paper's robot)
REFERENCE_BODY_LENGTH_M = 0.55
#: options in metres that are the paper robot's geometry (the head window's cut, the
#: nose's place on it, the joints' zones): scaled with the body's length while at their
#: defaults; motion, wall and calibration tolerances are not
BODY_SCALED_OPTIONS: tuple[tuple[str, str], ...] = (
    ("silhouette", "head_cut_m"), ("body", "nose_offset_start_m"),
    ("body", "nose_offset_fallback_m"), ("body_fit", "joint_zone_m"))


def body_scaled_options(opts: VisionOptions, size: BodySize) -> VisionOptions:
    """``opts`` with the :data:`BODY_SCALED_OPTIONS` still at their defaults scaled by
    the body's length over 0.55 m (the same options for the paper robot's length)."""
    k = round(size.length_m / REFERENCE_BODY_LENGTH_M, 6)
    if k == 1.0:
        return opts
    changes: dict[str, dict[str, float]] = {}
    for group_name, key in BODY_SCALED_OPTIONS:
        group = getattr(opts, group_name, None)
        field_info = None if group is None else type(group).model_fields.get(key)
        if field_info is not None and getattr(group, key) == field_info.default:
            changes.setdefault(group_name, {})[key] = k * float(getattr(group, key))
    return opts.with_changes(**changes) if changes else opts


def make_scene(width: int, height: int, fps: float, sidecar: Sidecar,
               opts: VisionOptions, sidecar_path: str | Path | None = None) -> Scene:  # fmt: skip
    """The :class:`Scene` of a ``width`` x ``height`` video.

    ``sidecar_path`` locates the sidecar's ``robot`` file and a ``robot.yaml`` beside
    the videos (None: the sidecar's keys and the paper's robot only).
    """
    cam = CameraModel.from_sidecar(sidecar)
    mpp_stored = cam.metres_per_pixel()
    robot = robot_for_sidecar(sidecar_path, sidecar)
    size = body_size(robot)
    # the paper robot's proportions (width 0.10 of 0.55 m) set the windows' shape; another
    # aspect scales the areas (rounded: exactly 1 for any robot of these proportions)
    aspect = round(size.width_m / size.length_m / (0.1 / 0.55), 6)
    if opts.work.bin_factor is None:
        b = 2 if size.width_m / mpp_stored >= BIN_MIN_WIDTH_PX else 1
    else:
        b = max(1, int(opts.work.bin_factor))
    H, W = height // b, width // b
    geo_l = np.asarray(size.link_lengths_m, float)
    body_length = float(size.length_m)
    mpp = cam.metres_per_pixel() * b
    head_cut = body_scaled_options(opts, size).silhouette.head_cut_m
    geo = Geometry(mpp=mpp, head_cut_m=head_cut,
                   tank_size_m=(sidecar.tank_length_m, sidecar.tank_width_m),
                   head_length_m=float(geo_l[0]), mid_length_m=float(geo_l[1] + geo_l[2]),
                   fin_length_m=float(geo_l[3]))  # fmt: skip
    # silhouette ~ body length x mean width 0.07 (+ fin): only sets search windows
    nominal_px = aspect * 0.13 * body_length**2 / mpp**2
    width_px = aspect * 0.1 * body_length / 0.55 / mpp
    X, Y, area = world_maps(cam, W, H, b)
    return Scene(sidecar=sidecar, fps=fps, cam=cam, bin=b, W=W, H=H, geo=geo,
                 body_length=body_length, head_length=float(geo_l[0]),
                 head_cm=float(size.head_cm_m), nominal_px=nominal_px,
                 step=max(1, int(width_px / 4.5)), X=X, Y=Y, area=area,
                 body=size, robot=robot)  # fmt: skip


class Binned:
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
        """The whole frame, binned (computed once)."""
        if self._full is None:
            self._full = self[0 : self.shape[0], 0 : self.shape[1]]
        return self._full


def work_view(frame: np.ndarray, b: int) -> np.ndarray | Binned:
    """A decoded frame at the work resolution (binned lazily, per crop)."""
    return frame if b == 1 else Binned(frame, b)


def full_image(view: np.ndarray | Binned | YuvFrame) -> np.ndarray:
    """The whole image of a work view (BGR array)."""
    return view.full() if isinstance(view, Binned | YuvFrame) else view


def world_maps(cam: CameraModel, W: int, H: int,
               scale: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """World (x, y) of every work pixel centre and each pixel's world area (m^2).

    The lens + homography + depth mapping is smooth: bilinear interpolation of a
    :data:`WORLD_GRID_PX` grid is exact to ~1e-3 px, and 60x cheaper than mapping every
    pixel.  The area is ``|det d(x, y) / d(u, v)|`` from the grid's finite differences.
    """
    g = WORLD_GRID_PX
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


def expand(bbox: tuple[int, int, int, int], margin: float, W: int, H: int,
           shift: tuple[float, float] = (0.0, 0.0)) -> tuple[int, int, int, int]:  # fmt: skip
    """A box (x0, y0, x1, y1) grown by ``margin`` and stretched by ``shift``, clipped to
    the ``W`` x ``H`` image."""
    x0, y0, x1, y1 = bbox
    dx, dy = shift
    m = int(math.ceil(margin))
    return (
        max(0, int(math.floor(x0 + min(dx, 0))) - m),
        max(0, int(math.floor(y0 + min(dy, 0))) - m),
        min(W, int(math.ceil(x1 + max(dx, 0))) + m),
        min(H, int(math.ceil(y1 + max(dy, 0))) + m),
    )


# --------------------------------------------------------------------------------------
# "fish never found": what size was looked for, and what was there
# --------------------------------------------------------------------------------------


def _sample_frames(path: str | Path, n_frames: int, k: int = 9) -> list[np.ndarray]:
    """``k`` frames spread over the video's first ``n_frames`` (BGR, stored resolution)."""
    cap = cv2.VideoCapture(str(path))
    want = set(np.linspace(0, max(0, n_frames - 1), k).round().astype(int).tolist())
    out: list[np.ndarray] = []
    try:
        for i in range(max(want) + 1 if want else 0):
            if not cap.grab():
                break
            if i in want:
                ok, f = cap.retrieve()
                if ok:
                    out.append(f)
    finally:
        cap.release()
    return out


def largest_candidate(scene: Scene, opts: VisionOptions,
                      frames: list[np.ndarray]) -> tuple[float, float] | None:  # fmt: skip
    """Area and length (work px) of the largest blob the coarse search sees, any size.

    The search of the learning step (:func:`pipeline.vision.learn.coarse_candidates`,
    against the frames' median) run with size windows that together span every size,
    so that a body of another size than the one looked for is reported.  None: no
    blob at all (or fewer than two frames).
    """
    from pipeline.vision.background import BackgroundModel
    from pipeline.vision.learn import coarse_candidates, foreground_params
    from pipeline.vision.pose import Appearance

    if len(frames) < 2:
        return None
    samples = [full_image(work_view(f, scene.bin)) for f in frames]
    step = min(scene.step, 2)  # fine enough for a body much smaller than looked for
    bg = BackgroundModel(samples, tile=16)
    lo = bg.lowres(step)
    lo.compute_all()
    generic = Appearance(d=np.zeros(3), fish=np.zeros(3), delta=np.zeros(3),
                         params=foreground_params(opts), area_m2=float("nan"))  # fmt: skip
    s2 = float(step**2)
    best: tuple[float, float] | None = None
    for smp in samples:
        # each call keeps blobs of 0.25...4 x its nominal area: 16^k spans all sizes
        for nominal in s2 * 4.0 * 16.0 ** np.arange(6):
            for c in coarse_candidates(smp, lo, step, generic, float(nominal)):
                if best is None or c.area_px > best[0]:
                    m = cv2.moments(c.mask, binaryImage=True)
                    l1 = 0.5 * (m["mu20"] + m["mu02"] + math.hypot(m["mu20"] - m["mu02"],
                                                                   2 * m["mu11"]))
                    length = 4.0 * math.sqrt(max(l1, 0.0) / max(m["m00"], 1.0)) * step
                    best = (float(c.area_px), float(length))
    return best


def never_found_line(path: str | Path, scene: Scene, opts: VisionOptions, n_frames: int,
                     what: str) -> str:  # fmt: skip
    """The one-line "fish never found" error: the size looked for in pixels, the file
    that set it, and the largest candidate the search saw in the first ``n_frames``."""
    mpp = scene.cam.metres_per_pixel()  # stored pixels
    b2 = scene.bin**2
    source = scene.body.file if scene.body is not None else "default robot"
    looked = (f"it looked for a body {scene.body_length:.3g} m = {scene.body_length / mpp:.0f} "
              f"px long, ~{scene.nominal_px * b2:.0f} px in area (size set by {source}) at "
              f"the sidecar's {1e3 * mpp:.2f} mm/px")  # fmt: skip
    try:
        big = largest_candidate(scene, opts, _sample_frames(path, n_frames))
    except (cv2.error, ValueError, MemoryError):
        big = None
    if big is None:
        seen = "no candidate blob at all in those frames"
    else:
        seen = (f"the largest candidate seen is {big[1] * scene.bin:.0f} px long "
                f"({big[1] * scene.geo.mpp:.3g} m), {big[0] * b2:.0f} px in area")
    return (f"{path}: fish never found ({what}); {looked}; {seen}; check that the sidecar's "
            "tank corners and tank_size_m belong to this video and that the body's size is "
            "right: name a robot description ('robot') or give 'body_length_m' in the "
            "sidecar (docs/robot.md)")
