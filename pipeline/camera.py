"""Pixel <-> tank-metre mapping (:class:`CameraModel`) and the virtual tank's true camera.

World frame (contract): origin at the first tank corner, x along the long side, y to the
left of x, z up; the plane z = 0 is the water surface, where the tank corners of the
sidecar are measured.

:class:`CameraModel` is what the pipeline builds from a sidecar's ``calibration``:

* raw pixel -> undistorted pixel (``cv2.undistortPoints`` with ``P = K``, iterated to
  convergence: OpenCV's default of 5 fixed iterations leaves ~0.1 px near the corners);
* undistorted pixel -> surface-plane point by the homography of the 4 tank corners;
* surface-plane point -> point at the swim depth ``d`` below the surface.  The ray through
  the surface point continues, refracted, to depth d, so the body is farther from the
  camera's nadir than its surface intersection.  The camera height H this needs is not in
  the sidecar; it is recovered from K and the 4 corners (planar PnP).  With refractive
  index n = 1 this is the straight-ray rule ``p = C + (p_s - C) (H + d) / H``; by default
  n = 1.333 (water): ``r = r_s + d tan(theta_w)``, ``sin(theta_w) = sin(theta_a) / n``.

:class:`PinholeCamera` is the renderer's ground-truth camera (intrinsics, pose,
distortion); it writes the sidecar calibration a real lab would measure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.io import PipelineError

if TYPE_CHECKING:  # pragma: no cover
    from pipeline.contract import Calibration, Sidecar

#: refractive index of (fresh) water at room temperature.
WATER_REFRACTIVE_INDEX = 1.333

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 60, 1e-10)


def _as_points(a: Any) -> tuple[np.ndarray, tuple[int, ...]]:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape[-1] != 2:
        raise ValueError(f"expected points of shape (..., 2), got {arr.shape}")
    return arr.reshape(-1, 2), arr.shape[:-1]


def undistort_pixels(uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Raw (distorted) pixels -> ideal pixels of the same K, iterated to convergence."""
    pts = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if dist is None or not np.any(dist):
        return pts.reshape(-1, 2).copy()
    try:  # OpenCV >= 4.x with criteria in undistortPoints (5.x)
        out = cv2.undistortPoints(pts, K, dist, R=None, P=K, criteria=_UNDISTORT_CRITERIA)
    except (cv2.error, TypeError):  # older: the iterative variant has its own name
        out = cv2.undistortPointsIter(pts, K, dist, None, K, _UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def distort_pixels(uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Ideal pixels -> raw pixels: the forward lens model (``cv2.projectPoints``)."""
    pts = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if dist is None or not np.any(dist):
        return pts.copy()
    n = np.empty((len(pts), 3))
    n[:, 0] = (pts[:, 0] - K[0, 2]) / K[0, 0]
    n[:, 1] = (pts[:, 1] - K[1, 2]) / K[1, 1]
    n[:, 2] = 1.0
    out, _ = cv2.projectPoints(n, np.zeros(3), np.zeros(3), K, dist)
    return out.reshape(-1, 2)


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Projective map of (N, 2) points."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    q = p @ H[:, :2].T + H[:, 2]
    return q[:, :2] / q[:, 2:3]


def homography_4pt(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Exact homography of 4 point pairs in float64 (``cv2.getPerspectiveTransform``
    takes float32 only, which costs ~0.01 px)."""
    s = np.asarray(src, dtype=np.float64).reshape(4, 2)
    d = np.asarray(dst, dtype=np.float64).reshape(4, 2)

    # normalise both sides (Hartley) so the 8x8 system is well conditioned
    def norm(p: np.ndarray) -> np.ndarray:
        m = p.mean(axis=0)
        sc = math.sqrt(2.0) / max(np.mean(np.hypot(*(p - m).T)), 1e-12)
        return np.array([[sc, 0, -sc * m[0]], [0, sc, -sc * m[1]], [0, 0, 1.0]])

    Ts, Td = norm(s), norm(d)
    sn, dn = apply_homography(Ts, s), apply_homography(Td, d)
    A = np.zeros((8, 8))
    b = np.zeros(8)
    for i, ((x, y), (u, v)) in enumerate(zip(sn, dn, strict=True)):
        A[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        A[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
        b[2 * i], b[2 * i + 1] = u, v
    h = np.linalg.solve(A, b)
    Hn = np.append(h, 1.0).reshape(3, 3)
    H = np.linalg.inv(Td) @ Hn @ Ts
    return H / H[2, 2]


def surface_to_depth(
    ps: np.ndarray, centre: np.ndarray, depth: float | np.ndarray, n: float
) -> np.ndarray:
    """Surface-plane intersection of a camera ray -> horizontal position at ``depth`` below.

    Parameters
    ----------
    ps : (N, 2) surface-plane points (z = 0).
    centre : camera centre (3,), height ``centre[2] > 0``.
    depth : depth below the surface, m (>= 0).
    n : refractive index below the surface (1 = straight rays).
    """
    c = centre[:2]
    h = float(centre[2])
    d = np.asarray(ps, float) - c
    rs = np.hypot(d[:, 0], d[:, 1])
    sin_a = rs / np.hypot(rs, h)
    sin_w = sin_a / n
    tan_w = sin_w / np.sqrt(1.0 - sin_w**2)
    scale = np.where(rs > 1e-12, (rs + np.asarray(depth) * tan_w) / np.maximum(rs, 1e-12), 1.0)
    return c + d * scale[:, None]


def depth_to_surface(
    p: np.ndarray, centre: np.ndarray, depth: float | np.ndarray, n: float
) -> np.ndarray:
    """Point at ``depth`` below the surface -> where its camera ray crosses the surface.

    Inverse of :func:`surface_to_depth`: solves ``r_s + depth tan(theta_w(r_s)) = r`` by
    Newton's method (monotone in ``r_s``; 6 steps reach 1e-12 m).
    """
    c = centre[:2]
    h = float(centre[2])
    d = np.asarray(p, float) - c
    r = np.hypot(d[:, 0], d[:, 1])
    depth = np.broadcast_to(np.asarray(depth, float), r.shape)
    rs = r * h / (h + depth / n)  # paraxial start
    for _ in range(8):
        rho = np.hypot(rs, h)
        sin_w = rs / rho / n
        cos_w = np.sqrt(1.0 - sin_w**2)
        f = rs + depth * sin_w / cos_w - r
        df = 1.0 + depth * (h * h / (n * rho**3)) / cos_w**3
        rs = rs - f / df
    scale = np.where(r > 1e-12, rs / np.maximum(r, 1e-12), 1.0)
    return c + d * scale[:, None]


def _pose_from_plane(
    H_world_from_px: np.ndarray, K: np.ndarray, tank_size_m: Sequence[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera pose from the surface-plane homography and K (planar PnP, IPPE).

    Returns ``(rvec, tvec, centre)``: world->camera rotation vector, translation and the
    camera centre in world coordinates.
    """
    L, W = map(float, tank_size_m)
    world = np.array([[0, 0, 0], [L, 0, 0], [L, W, 0], [0, W, 0]], dtype=np.float64)
    # the corners' ideal pixels, and a 5x5 grid to make the pose well determined
    gx, gy = np.meshgrid(np.linspace(0, L, 5), np.linspace(0, W, 5))
    grid = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    obj = np.vstack([world, grid])
    img = apply_homography(np.linalg.inv(H_world_from_px), obj[:, :2])
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise PipelineError(
            "calibration: camera pose from the tank corners failed; check the corners"
        )
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    centre = (-R.T @ tvec).ravel()
    return rvec.ravel(), tvec.ravel(), centre


class CameraModel:
    """The pipeline's pixel <-> tank-metre mapping of one video.

    Parameters
    ----------
    homography : (3, 3)
        undistorted pixels (raw pixels when there is no ``camera_matrix``) -> world metres
        in the water-surface plane z = 0.
    camera_matrix, dist_coeffs : keyword-only, optional
        lens model (OpenCV conventions).
    swim_depth_m : keyword-only
        depth of the tracked body below the surface plane (the default plane of
        :meth:`pixel_to_world` / :meth:`world_to_pixel`).
    tank_size_m : keyword-only
        tank floor size (L, W).
    refractive_index : keyword-only
        index below the surface plane; 1.0 gives straight rays.
    """

    def __init__(
        self,
        homography: np.ndarray,
        *,
        camera_matrix: np.ndarray | None = None,
        dist_coeffs: np.ndarray | None = None,
        swim_depth_m: float = 0.0,
        tank_size_m: Sequence[float] = DEFAULT_TANK_SIZE_M,
        refractive_index: float = WATER_REFRACTIVE_INDEX,
    ) -> None:
        self.H = np.asarray(homography, dtype=np.float64)
        self.H_inv = np.linalg.inv(self.H)
        self.K = None if camera_matrix is None else np.asarray(camera_matrix, dtype=np.float64)
        self.dist = (
            None if dist_coeffs is None else np.asarray(dist_coeffs, dtype=np.float64).ravel()
        )
        self.swim_depth_m = float(swim_depth_m)
        self.tank_size_m = (float(tank_size_m[0]), float(tank_size_m[1]))
        self.refractive_index = float(refractive_index)
        self._centre: np.ndarray | None = None
        if self.swim_depth_m > 0 and self.K is None:
            raise PipelineError(
                "calibration: key 'camera_matrix' missing but swim_depth_m > 0; the depth "
                "correction needs K to recover the camera height (add camera_matrix)"
            )

    # ---- constructors -----------------------------------------------------------------
    @classmethod
    def from_corners(
        cls,
        corners_px: np.ndarray,
        *,
        camera_matrix: np.ndarray | None = None,
        dist_coeffs: np.ndarray | None = None,
        swim_depth_m: float = 0.0,
        tank_size_m: Sequence[float] = DEFAULT_TANK_SIZE_M,
        refractive_index: float = WATER_REFRACTIVE_INDEX,
    ) -> CameraModel:
        """From the 4 raw-pixel tank corners at world (0,0), (L,0), (L,W), (0,W)."""
        K = None if camera_matrix is None else np.asarray(camera_matrix, dtype=np.float64)
        dist = None if dist_coeffs is None else np.asarray(dist_coeffs, dtype=np.float64)
        c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
        if K is not None:
            c = undistort_pixels(c, K, dist)
        L, W = map(float, tank_size_m)
        world = np.array([[0, 0], [L, 0], [L, W], [0, W]], dtype=np.float64)
        H = homography_4pt(c, world)
        return cls(
            H,
            camera_matrix=K,
            dist_coeffs=dist,
            swim_depth_m=swim_depth_m,
            tank_size_m=tank_size_m,
            refractive_index=refractive_index,
        )

    @classmethod
    def from_calibration(
        cls,
        calibration: Calibration,
        *,
        tank_size_m: Sequence[float] = DEFAULT_TANK_SIZE_M,
        refractive_index: float = WATER_REFRACTIVE_INDEX,
    ) -> CameraModel:
        """From a validated :class:`pipeline.contract.Calibration` (corners win over H)."""
        common: dict[str, Any] = {
            "camera_matrix": calibration.camera_matrix,
            "dist_coeffs": calibration.dist_coeffs,
            "swim_depth_m": calibration.swim_depth_m,
            "tank_size_m": tank_size_m,
            "refractive_index": refractive_index,
        }
        if common["camera_matrix"] is not None:
            common["camera_matrix"] = np.asarray(common["camera_matrix"], float)
        if common["dist_coeffs"] is not None:
            common["dist_coeffs"] = np.asarray(common["dist_coeffs"], float)
        if calibration.tank_corners_px is not None:
            return cls.from_corners(np.asarray(calibration.tank_corners_px, float), **common)
        return cls(np.asarray(calibration.homography, float), **common)

    @classmethod
    def from_sidecar(
        cls, sidecar: Sidecar, *, refractive_index: float = WATER_REFRACTIVE_INDEX
    ) -> CameraModel:
        """From a validated sidecar (its calibration and tank size)."""
        return cls.from_calibration(
            sidecar.calibration, tank_size_m=sidecar.tank_size_m, refractive_index=refractive_index
        )

    # ---- geometry ---------------------------------------------------------------------
    @property
    def camera_centre(self) -> np.ndarray:
        """Camera centre (x, y, H) in world metres (needs ``camera_matrix``)."""
        if self._centre is None:
            if self.K is None:
                raise PipelineError(
                    "calibration: key 'camera_matrix' missing; the camera position needs K"
                )
            _, _, centre = _pose_from_plane(self.H, self.K, self.tank_size_m)
            if centre[2] <= 0:
                raise PipelineError(
                    "calibration: camera lies below the water surface; the tank corners are "
                    "in the wrong order (need (0,0),(L,0),(L,W),(0,W), y left of x)"
                )
            self._centre = centre
        return self._centre

    @property
    def camera_height_m(self) -> float:
        """Camera height above the water-surface plane, m."""
        return float(self.camera_centre[2])

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels -> ideal (undistorted) pixels, shape kept."""
        pts, shape = _as_points(uv)
        if self.K is None:
            return pts.reshape(*shape, 2).copy()
        return undistort_pixels(pts, self.K, self.dist).reshape(*shape, 2)

    def distort(self, uv: np.ndarray) -> np.ndarray:
        """Ideal pixels -> raw pixels, shape kept."""
        pts, shape = _as_points(uv)
        if self.K is None:
            return pts.reshape(*shape, 2).copy()
        return distort_pixels(pts, self.K, self.dist).reshape(*shape, 2)

    def pixel_to_world(self, uv: np.ndarray, *, depth: float | None = None) -> np.ndarray:
        """Raw video pixels -> world metres (x, y) of a point ``depth`` below the surface.

        Parameters
        ----------
        uv : (..., 2) raw pixels.
        depth : keyword-only, m; default ``swim_depth_m``.
        """
        pts, shape = _as_points(uv)
        d = self.swim_depth_m if depth is None else float(depth)
        und = undistort_pixels(pts, self.K, self.dist) if self.K is not None else pts
        ps = apply_homography(self.H, und)
        if d != 0.0:
            ps = surface_to_depth(ps, self.camera_centre, d, self.refractive_index)
        return ps.reshape(*shape, 2)

    def world_to_pixel(self, xy: np.ndarray, z: float | None = None) -> np.ndarray:
        """World (x, y) at height ``z`` (m, z up; default ``-swim_depth_m``) -> raw pixels.

        Below the surface (z < 0) the ray refracts; above it (a rim, z > 0) it is straight.
        """
        pts, shape = _as_points(xy)
        z = -self.swim_depth_m if z is None else float(z)
        if z < 0:
            ps = depth_to_surface(pts, self.camera_centre, -z, self.refractive_index)
        elif z > 0:
            c = self.camera_centre
            ps = c[:2] + (pts - c[:2]) * (c[2] / (c[2] - z))
        else:
            ps = pts
        und = apply_homography(self.H_inv, ps)
        raw = distort_pixels(und, self.K, self.dist) if self.K is not None else und
        return raw.reshape(*shape, 2)

    def metres_per_pixel(self, xy: Sequence[float] | None = None) -> float:
        """Local ground sampling distance at ``xy`` (default tank centre), m/px."""
        if xy is None:
            xy = (self.tank_size_m[0] / 2, self.tank_size_m[1] / 2)
        p = np.asarray(xy, float)
        uv = self.world_to_pixel(np.array([p, p + [0.01, 0.0], p + [0.0, 0.01]]))
        du = np.hypot(*(uv[1] - uv[0])) + np.hypot(*(uv[2] - uv[0]))
        return 0.02 / du


# ======================================================================================
# The virtual tank's ground-truth camera
# ======================================================================================

#: reference resolution of the default intrinsics.
REF_WIDTH, REF_HEIGHT = 1280, 1024


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """A calibrated overhead camera: intrinsics, lens distortion and pose.

    Attributes
    ----------
    width, height : image size, px.
    fx, fy, cx, cy : intrinsics at this resolution, px.
    dist : (5,) OpenCV k1, k2, p1, p2, k3.
    R : (3, 3) world -> camera rotation.
    centre : (3,) camera centre in world metres (z = height above the water surface).
    refractive_index : of the water below z = 0 (for points under the surface).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray
    R: np.ndarray
    centre: np.ndarray
    tank_size_m: tuple[float, float] = DEFAULT_TANK_SIZE_M
    refractive_index: float = WATER_REFRACTIVE_INDEX

    # ---- construction -----------------------------------------------------------------
    @classmethod
    def default(
        cls,
        width: int = REF_WIDTH,
        height: int = REF_HEIGHT,
        *,
        tank_size_m: Sequence[float] = DEFAULT_TANK_SIZE_M,
        camera_height_m: float = 4.7,
        focal_px: float = 1045.0,
        principal_offset_px: tuple[float, float] = (6.0, -4.0),
        offset_m: tuple[float, float] = (0.04, -0.03),
        tilt_deg: tuple[float, float] = (1.2, -0.8),
        yaw_deg: float = 0.6,
        dist: Sequence[float] = (-0.12, 0.045, 0.0006, -0.0004, -0.006),
        seed: int | None = None,
    ) -> PinholeCamera:
        """A realistic lab camera centred over the tank.

        Parameters
        ----------
        width, height
            resolution; intrinsics scale with ``width / 1280`` (so 640x512 is the same
            lens and sensor binned 2x).
        tank_size_m, camera_height_m, focal_px (at 1280 px), principal_offset_px (at
        1280 px), offset_m (camera centre from the tank centre), tilt_deg (about the
        camera x and y axes), yaw_deg (about the optical axis), dist : keyword-only
            the nominal camera; with ``seed`` each is jittered a little (another
            mounting, another lens sample), as between labs.
        """
        L, W = map(float, tank_size_m)
        s = width / REF_WIDTH
        rng = np.random.default_rng(seed) if seed is not None else None
        for _attempt in range(100):
            f = focal_px
            off = np.asarray(offset_m, float)
            tilt = np.asarray(tilt_deg, float)
            yaw = float(yaw_deg)
            hgt = float(camera_height_m)
            dc = np.asarray(dist, float).copy()
            pp = np.asarray(principal_offset_px, float)
            if rng is not None:
                f *= 1.0 + 0.02 * rng.uniform(-1, 1)
                hgt *= 1.0 + 0.02 * rng.uniform(-1, 1)
                off = off + rng.uniform(-0.05, 0.05, 2)
                tilt = tilt + rng.uniform(-0.7, 0.7, 2)
                yaw += rng.uniform(-1.5, 1.5)
                dc[0] *= rng.uniform(0.7, 1.3)
                dc[1] *= rng.uniform(0.7, 1.3)
                pp = pp + rng.uniform(-8, 8, 2)
            cam = cls._build(width, height, L, W, f * s, pp * s, off, tilt, yaw, hgt, dc)
            # a lab mounts the camera so that the whole tank is in view: redraw otherwise
            c = cam.tank_corners_px()
            margin = 12.0 * s
            if rng is None or (
                np.all(c > margin) and np.all(c < np.array([width, height]) - 1 - margin)
            ):
                return cam
        raise ValueError("no camera jitter keeps the tank in view; widen the lens")

    @classmethod
    def _build(
        cls, width: int, height: int, L: float, W: float, f: float, pp: np.ndarray,
        off: np.ndarray, tilt: np.ndarray, yaw: float, hgt: float, dc: np.ndarray,
    ) -> PinholeCamera:  # fmt: skip
        # base orientation: optical axis down (-z), image right = +x, image down = -y;
        # then the small mounting errors.
        R_base = np.diag([1.0, -1.0, -1.0])
        R = (
            _rot("z", math.radians(yaw))
            @ _rot("x", math.radians(tilt[0]))
            @ _rot("y", math.radians(tilt[1]))
            @ R_base
        )
        centre = np.array([L / 2 + off[0], W / 2 + off[1], hgt])
        return cls(
            width=int(width),
            height=int(height),
            fx=float(f),
            fy=float(f),
            cx=(width - 1) / 2 + float(pp[0]),
            cy=(height - 1) / 2 + float(pp[1]),
            dist=dc,
            R=R,
            centre=centre,
            tank_size_m=(L, W),
        )

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same camera at another resolution (intrinsics scaled, pose kept)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    # ---- matrices -----------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def rvec(self) -> np.ndarray:
        return cv2.Rodrigues(self.R)[0].ravel()

    @property
    def tvec(self) -> np.ndarray:
        return -self.R @ self.centre

    # ---- projection -------------------------------------------------------------------
    def project(self, points: np.ndarray, *, refract: bool = True) -> np.ndarray:
        """World points (..., 3) -> raw (distorted) pixels (..., 2) via ``cv2.projectPoints``.

        Points below the water surface (z < 0) are seen through it: with ``refract`` the
        ray bends at z = 0 (exact Snell refraction at a flat surface).
        """
        p = np.asarray(points, dtype=np.float64)
        shape = p.shape[:-1]
        p = p.reshape(-1, 3)
        if refract:
            under = p[:, 2] < 0
            if np.any(under):
                p = p.copy()
                p[under, :2] = depth_to_surface(
                    p[under, :2], self.centre, -p[under, 2], self.refractive_index
                )
                p[under, 2] = 0.0
        out, _ = cv2.projectPoints(p, self.rvec, self.tvec, self.K, self.dist)
        return out.reshape(*shape, 2)

    def project_xy(self, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
        """World (x, y) (..., 2) at height ``z`` -> raw pixels (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        pts = np.concatenate([xy, np.full(xy.shape[:-1] + (1,), float(z))], axis=-1)
        return self.project(pts)

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (..., 2) -> unit ray directions in world (..., 3) from :attr:`centre`."""
        pts, shape = _as_points(uv)
        und = undistort_pixels(pts, self.K, self.dist)
        n = np.c_[
            (und[:, 0] - self.cx) / self.fx, (und[:, 1] - self.cy) / self.fy, np.ones(len(und))
        ]
        d = n @ self.R  # = (R^T n^T)^T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d.reshape(*shape, 3)

    def tank_corners_px(self) -> np.ndarray:
        """(4, 2) raw pixels of the tank corners at the waterline, contract order."""
        L, W = self.tank_size_m
        return self.project(np.array([[0, 0, 0], [L, 0, 0], [L, W, 0], [0, W, 0]], float))

    def to_sidecar_calibration(self, *, swim_depth_m: float = 0.0) -> dict[str, Any]:
        """The ``calibration`` object a lab would write for this camera (JSON-ready)."""
        return {
            "tank_corners_px": [[float(u), float(v)] for u, v in self.tank_corners_px()],
            "camera_matrix": self.K.tolist(),
            "dist_coeffs": [float(x) for x in self.dist],
            "swim_depth_m": float(swim_depth_m),
        }

    def camera_model(self, *, swim_depth_m: float = 0.0) -> CameraModel:
        """The pipeline's :class:`CameraModel` built from this camera's sidecar calibration."""
        return CameraModel.from_corners(
            self.tank_corners_px(),
            camera_matrix=self.K,
            dist_coeffs=self.dist,
            swim_depth_m=swim_depth_m,
            tank_size_m=self.tank_size_m,
            refractive_index=self.refractive_index,
        )


def calibration_round_trip_error(
    camera: PinholeCamera, *, swim_depth_m: float = 0.0, n: int = 21
) -> dict[str, float]:
    """How well the sidecar calibration reproduces the true camera over the tank.

    Compares, on an ``n x n`` grid over the tank at the swim depth, the true projection
    (:meth:`PinholeCamera.project`) with :meth:`CameraModel.world_to_pixel` of the model
    built from :meth:`PinholeCamera.to_sidecar_calibration`, and the world round trip
    ``pixel_to_world(project(p))``.

    Returns
    -------
    dict
        ``max_px``, ``rms_px`` (projection), ``max_mm``, ``rms_mm`` (world round trip).
    """
    model = camera.camera_model(swim_depth_m=swim_depth_m)
    L, W = camera.tank_size_m
    gx, gy = np.meshgrid(np.linspace(0.02, L - 0.02, n), np.linspace(0.02, W - 0.02, n))
    xy = np.c_[gx.ravel(), gy.ravel()]
    truth_px = camera.project_xy(xy, z=-swim_depth_m)
    model_px = model.world_to_pixel(xy)
    dpx = np.hypot(*(truth_px - model_px).T)
    back = model.pixel_to_world(truth_px)
    dmm = 1e3 * np.hypot(*(back - xy).T)
    return {
        "max_px": float(dpx.max()),
        "rms_px": float(np.sqrt(np.mean(dpx**2))),
        "max_mm": float(dmm.max()),
        "rms_mm": float(np.sqrt(np.mean(dmm**2))),
    }
