"""The video's fixed geometry: work resolution, world maps, robot size in pixels.

:func:`make_scene` computes once per video what every later step looks up: the work
resolution (full or 2x2-binned), each work pixel's world position and area, the robot's
link lengths, and the search windows' sizes in pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.camera import CameraModel
from pipeline.contract import Sidecar
from pipeline.model.params import BodyParams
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
    body_length, head_length, head_cm : the robot's length, head-link length and the
        head link's centre of mass behind the nose, m.
    nominal_px : expected silhouette area, work px (only sets search windows).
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

    @property
    def scale(self) -> int:
        """Original pixels per work pixel."""
        return self.bin

    @property
    def roi_margin(self) -> float:
        """Margin (work pixels) by which the last box is grown into the next ROI."""
        return max(5.0, 0.04 / self.geo.mpp)


def make_scene(width: int, height: int, fps: float, sidecar: Sidecar,
               opts: VisionOptions) -> Scene:  # fmt: skip
    """The :class:`Scene` of a ``width`` x ``height`` video."""
    cam = CameraModel.from_sidecar(sidecar)
    mpp_stored = cam.metres_per_pixel()
    if opts.work.bin_factor is None:
        b = 2 if 0.1 / mpp_stored >= BIN_MIN_WIDTH_PX else 1
    else:
        b = max(1, int(opts.work.bin_factor))
    H, W = height // b, width // b
    body = BodyParams()
    geo_l = body.arrays()["length"]
    body_length = float(body.body_length)
    mpp = cam.metres_per_pixel() * b
    geo = Geometry(mpp=mpp, head_cut_m=opts.silhouette.head_cut_m,
                   tank_size_m=(sidecar.tank_length_m, sidecar.tank_width_m),
                   head_length_m=float(geo_l[0]), mid_length_m=float(geo_l[1] + geo_l[2]),
                   fin_length_m=float(geo_l[3]))  # fmt: skip
    # silhouette ~ body length x mean width 0.07 (+ fin): only sets search windows
    nominal_px = 0.13 * body_length**2 / mpp**2
    width_px = 0.1 * body_length / 0.55 / mpp
    X, Y, area = world_maps(cam, W, H, b)
    return Scene(sidecar=sidecar, fps=fps, cam=cam, bin=b, W=W, H=H, geo=geo,
                 body_length=body_length, head_length=float(geo_l[0]),
                 head_cm=float(body.arrays()["lc"][0]), nominal_px=nominal_px,
                 step=max(1, int(width_px / 4.5)), X=X, Y=Y, area=area)  # fmt: skip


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
