"""Static tank background and the time-varying light of the virtual tank.

A :class:`Scene` ray-traces every pixel of the true camera once (through the lens model,
refracted at the water surface) onto the tank's surfaces -- floor, walls below and above
the waterline, the rim, the lab floor outside -- and shades them procedurally:

* ``look="dark_on_light"``: a light grey liner or white tiles with a painted grid, mild
  caustics, one or two diffuse glare patches;
* ``look="colour_on_blue"``: blue pool tiles with light grout, strong caustics and several
  blown-out glare patches from the ceiling lights.

Everything that changes per frame is designed to be cheap (the renderer's budget is
~10 ms per 1280x1024 frame on one core):

* caustics: the bright web where smooth random fields cross zero.  A field is animated as
  ``sum_j A_j cos(w_j t) + B_j sin(w_j t)`` of precomputed low-resolution fields (a
  stationary random field at every t that morphs continuously), then upsampled with
  ``cv2.resize`` -- a few multiply-adds on a 1/4-resolution grid per frame;
* glare: fixed reflections of the ceiling lights, each a super-Gaussian envelope broken
  into shimmering fragments by the same trick on its small ROI;
* lighting drift: a slow global gain folded into the caustic gain map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.camera import PinholeCamera

LOOKS: tuple[str, ...] = ("dark_on_light", "colour_on_blue")

# surface kinds of the ray-traced background
FLOOR, WALL_WET, WALL_DRY, RIM, LAB = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class TankGeometry:
    """The tank around the contract's world frame (metres; z = 0 is the water surface).

    The floor size comes from the camera's ``tank_size_m``; the rest is the build.
    """

    water_depth: float = 0.6
    rim_height: float = 0.08  # wall top above the waterline
    wall_thickness: float = 0.05
    stand_height: float = 0.12  # lab floor lies at z = -(water_depth + stand_height)


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------


def _hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random number in [0, 1) per integer cell (tile jitter)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return ((h & 0xFFFFFF).astype(np.float64)) / float(0x1000000)


def _value_noise(
    rng: np.random.Generator, X: np.ndarray, Y: np.ndarray, scale_m: float, extent: float = 12.0
) -> np.ndarray:
    """Smooth noise (unit std approx.) of feature size ``scale_m`` at world coords (X, Y)."""
    n = int(math.ceil(extent / scale_m)) + 4
    grid = rng.standard_normal((n, n)).astype(np.float32)
    grid = cv2.GaussianBlur(grid, (0, 0), 0.8)
    grid /= grid.std() + 1e-9
    # world origin at the grid's centre-ish so negative coordinates (lab floor) are covered
    mx = ((X + extent / 2) / scale_m).astype(np.float32)
    my = ((Y + extent / 2) / scale_m).astype(np.float32)
    return cv2.remap(grid, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def _line_cov(coord: np.ndarray, period: float, width: float, fp: np.ndarray) -> np.ndarray:
    """Anti-aliased coverage of lines of ``width`` every ``period`` (box filter of ``fp``)."""
    f = coord / period
    dist = np.abs(f - np.round(f)) * period
    return np.clip((0.5 * width - dist) / np.maximum(fp, 1e-6) + 0.5, 0.0, 1.0)


def _band_limited_field(
    rng: np.random.Generator, shape: tuple[int, int], cell: float, k0: float, bw: float
) -> np.ndarray:
    """Gaussian random field with a ring spectrum at wavenumber k0 (rad/m), unit std."""
    ny, nx = shape
    ky = np.fft.fftfreq(ny, d=cell) * 2 * np.pi
    kx = np.fft.rfftfreq(nx, d=cell) * 2 * np.pi
    k = np.hypot(ky[:, None], kx[None, :])
    amp = np.exp(-0.5 * ((k - k0) / bw) ** 2)
    spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
    f = np.fft.irfft2(spec, s=shape)
    return (f / (f.std() + 1e-12)).astype(np.float32)


@dataclass
class _Glare:
    x0: int
    y0: int
    size: tuple[int, int]  # (h, w) of the ROI in frame pixels
    envelope: np.ndarray  # (h2, w2) float32 in [0, 1], at 1/_GLARE_DS resolution
    core: np.ndarray  # (h2, w2) float32, the always-on blown-out lamp image
    fields: np.ndarray  # (2J, h2, w2) float32 glitter fields
    omegas: np.ndarray  # (J,)
    colour: np.ndarray  # (3,) BGR per unit
    peak: float


#: glare is computed at 1/2 resolution and upsampled (its fragments are a few px wide).
_GLARE_DS = 2


# --------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------

#: ray-traced geometry per camera + tank (the expensive, look-independent part).
_TRACE_CACHE: dict[tuple, dict] = {}


def camera_fingerprint(camera: PinholeCamera, tank: TankGeometry) -> tuple:
    """Hashable identity of a true camera and tank build (key of the scene caches)."""
    cam = camera
    return (
        cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.refractive_index,
        cam.tank_size_m, cam.dist.tobytes(), cam.R.tobytes(), cam.centre.tobytes(), tank,
    )  # fmt: skip


class Scene:
    """Background, caustic light and glare of one virtual-tank recording.

    Parameters
    ----------
    camera
        the true camera (its resolution is the frame size).
    look : keyword-only
        ``"dark_on_light"`` or ``"colour_on_blue"``.
    seed : keyword-only
        everything random (textures, lights, colours) derives from it.
    tank : keyword-only
        tank build (depth, rim).
    caustic_strength, glare_strength : keyword-only, optional
        multipliers of the look's default amplitudes (0 switches them off).
    lighting_drift : keyword-only
        amplitude of the slow global light drift (fraction).
    caustic_downsample : keyword-only
        the caustic field is computed at 1/this resolution and upsampled.
    """

    def __init__(
        self,
        camera: PinholeCamera,
        *,
        look: str = "dark_on_light",
        seed: int = 0,
        tank: TankGeometry | None = None,
        caustic_strength: float = 1.0,
        glare_strength: float = 1.0,
        lighting_drift: float = 0.02,
        caustic_downsample: int = 4,
    ) -> None:
        if look not in LOOKS:
            raise ValueError(f"look must be one of {LOOKS}, got {look!r}")
        self.camera = camera
        self.look = look
        self.tank = tank or TankGeometry()
        self.W, self.H = camera.width, camera.height
        self.rng = np.random.default_rng([int(seed), 0x5CE7E])
        self.lighting_drift = float(lighting_drift)
        self.ds = int(caustic_downsample)
        self._drift_phase = self.rng.uniform(0, 2 * np.pi, 3)
        self._load_trace()
        self._shade()
        self._caustic_setup(float(caustic_strength))
        self._glare_setup(float(glare_strength))

    # ---- geometry -----------------------------------------------------------------
    def _rays_full(self) -> np.ndarray:
        """World ray directions of every pixel, (H, W, 3).

        The lens inverse is evaluated on an 8-px grid and interpolated (the distortion is
        smooth: the interpolation error is < 0.01 px) -- 60x faster than per pixel.
        """
        cam = self.camera
        step = 8
        gu = np.arange(0, self.W + step, step, dtype=float)
        gv = np.arange(0, self.H + step, step, dtype=float)
        uu, vv = np.meshgrid(gu, gv)
        d = cam.pixel_rays(np.stack([uu, vv], axis=-1)).astype(np.float32)
        mx, my = np.meshgrid(
            np.arange(self.W, dtype=np.float32) / step, np.arange(self.H, dtype=np.float32) / step
        )
        out = np.empty((self.H, self.W, 3), np.float32)
        for c in range(3):
            out[..., c] = cv2.remap(d[..., c], mx, my, cv2.INTER_LINEAR)
        out /= np.linalg.norm(out, axis=-1, keepdims=True)
        return out

    _TRACE_KEYS = ("kind", "hit", "path", "along", "cos_axis", "footprint", "fresnel", "m_per_px")

    def _load_trace(self) -> None:
        """The ray-traced geometry, shared by every trial of one camera (cached: ~1.5 s)."""
        key = camera_fingerprint(self.camera, self.tank)
        hit = _TRACE_CACHE.get(key)
        if hit is None:
            self._trace()
            hit = {k: getattr(self, k) for k in self._TRACE_KEYS}
            for v in hit.values():
                if isinstance(v, np.ndarray):
                    v.setflags(write=False)  # shared between scenes: never modified
            if len(_TRACE_CACHE) >= 2:
                _TRACE_CACHE.pop(next(iter(_TRACE_CACHE)))
            _TRACE_CACHE[key] = hit
        for k, v in hit.items():
            setattr(self, k, v)

    def _trace(self) -> None:
        """Per pixel: surface kind, hit point, water path, Fresnel factor, footprint."""
        cam, tk = self.camera, self.tank
        L, Wd = cam.tank_size_m
        C = cam.centre.astype(np.float64)
        d = self._rays_full().astype(np.float64)
        dx, dy, dz = d[..., 0], d[..., 1], np.minimum(d[..., 2], -1e-6)
        kind = np.full((self.H, self.W), LAB, np.uint8)
        hit = np.zeros((self.H, self.W, 3))
        path = np.zeros((self.H, self.W))  # metres travelled in water
        along = np.zeros((self.H, self.W))  # wall / rim coordinate along the perimeter

        def inside(x: np.ndarray, y: np.ndarray, m: float = 0.0) -> np.ndarray:
            return (x > -m) & (x < L + m) & (y > -m) & (y < Wd + m)

        t_rim = (tk.rim_height - C[2]) / dz
        xr, yr = C[0] + t_rim * dx, C[1] + t_rim * dy
        t0 = -C[2] / dz
        xs, ys = C[0] + t0 * dx, C[1] + t0 * dy
        in_rim_plane = inside(xr, yr)
        water = in_rim_plane & inside(xs, ys)
        dry = in_rim_plane & ~water
        rim = ~in_rim_plane & inside(xr, yr, tk.wall_thickness)
        lab = ~in_rim_plane & ~rim

        # --- water: refract (Snell) and run to the floor or an under-water wall
        n = cam.refractive_index
        eta = 1.0 / n
        cosi = -dz
        cost = np.sqrt(np.maximum(0.0, 1.0 - eta**2 * (1.0 - cosi**2)))
        wx, wy, wz = eta * dx, eta * dy, eta * dz + (eta * cosi - cost)
        big = 1e9
        t_floor = tk.water_depth / np.maximum(-wz, 1e-9)
        tx = np.where(
            wx > 0,
            (L - xs) / np.where(wx > 0, wx, 1),
            np.where(wx < 0, -xs / np.where(wx < 0, wx, 1), big),
        )
        ty = np.where(
            wy > 0,
            (Wd - ys) / np.where(wy > 0, wy, 1),
            np.where(wy < 0, -ys / np.where(wy < 0, wy, 1), big),
        )
        tw = np.minimum.reduce([t_floor, tx, ty])
        qx, qy, qz = xs + tw * wx, ys + tw * wy, tw * wz
        on_floor = water & (t_floor <= np.minimum(tx, ty))
        on_wwall = water & ~on_floor
        kind[on_floor] = FLOOR
        kind[on_wwall] = WALL_WET
        hit[water] = np.stack([qx, qy, qz], -1)[water]
        path[water] = tw[water]
        self.fresnel = np.where(water, 0.02 + 0.98 * (1.0 - cosi) ** 5, 0.0).astype(np.float32)

        # --- dry inner wall between the waterline and the rim (straight rays)
        tdx = np.where(
            dx > 0,
            (L - C[0]) / np.where(dx > 0, dx, 1),
            np.where(dx < 0, -C[0] / np.where(dx < 0, dx, 1), big),
        )
        tdy = np.where(
            dy > 0,
            (Wd - C[1]) / np.where(dy > 0, dy, 1),
            np.where(dy < 0, -C[1] / np.where(dy < 0, dy, 1), big),
        )
        td = np.minimum(tdx, tdy)
        kind[dry] = WALL_DRY
        hit[dry] = (C + td[..., None] * d)[dry]

        # --- rim top and lab floor
        kind[rim] = RIM
        hit[rim] = np.stack([xr, yr, np.full_like(xr, tk.rim_height)], -1)[rim]
        z_lab = -(tk.water_depth + tk.stand_height)
        t_lab = (z_lab - C[2]) / dz
        hit[lab] = (C + t_lab[..., None] * d)[lab]
        kind[lab] = LAB

        # perimeter coordinate for walls and rim: position along the nearest wall
        hx, hy = hit[..., 0], hit[..., 1]
        dist_x = np.minimum(np.abs(hx), np.abs(hx - L))
        dist_y = np.minimum(np.abs(hy), np.abs(hy - Wd))
        along[:] = np.where(dist_x < dist_y, hy, hx)
        self.kind = kind
        self.hit = hit.astype(np.float32)
        self.path = path.astype(np.float32)
        self.along = along.astype(np.float32)
        # cosine of the angle to the optical axis (row 2 of R is the axis in world coordinates)
        self.cos_axis = (d @ self.camera.R[2]).astype(np.float32)
        # pixel footprint (m/px) for anti-aliasing procedural lines
        gx = np.gradient(hit[..., 0], axis=1)
        gy = np.gradient(hit[..., 1], axis=0)
        nominal = float(np.median(np.abs(gx[kind == FLOOR]))) if np.any(kind == FLOOR) else 0.005
        fp = np.sqrt(gx**2 + gy**2) / math.sqrt(2)
        self.footprint = np.clip(fp, 0.6 * nominal, 2.0 * nominal).astype(np.float32)
        self.m_per_px = nominal

    # ---- shading -------------------------------------------------------------------
    def _shade(self) -> None:
        """Procedural albedo x illumination of every surface, water colour, vignetting.

        The steps draw from ``self.rng`` in a fixed order (textures, wet surfaces, their
        markings, lights and water, dry surfaces, white balance): a seed gives one tank.
        """
        rng = self.rng
        X, Y = self.hit[..., 0], self.hit[..., 1]
        blue = self.look == "colour_on_blue"
        img = np.zeros((self.H, self.W, 3), np.float32)
        mott = _value_noise(rng, X, Y, 0.35) * 0.6 + _value_noise(rng, X, Y, 0.08) * 0.4
        fine = _value_noise(rng, X, Y, 0.012)

        # ---------------- floor and under-water walls
        albedo, base = self._wet_albedo(mott, fine)
        albedo = self._floor_marks(albedo)
        under, wet = self._underwater(albedo)
        img[wet] = under[wet]

        # ---------------- dry wall above the waterline, rim, lab floor
        self._dry_surfaces(img, base, mott, fine)

        # sky / ceiling reflected by the water surface (Fresnel), then lens vignetting
        ceiling = 190.0 if blue else 160.0
        img += (self.fresnel * ceiling)[..., None]
        vig = np.clip(self.cos_axis, 0.3, 1.0) ** 2.6
        img *= vig[..., None]
        # white balance of this camera
        img *= np.array([rng.uniform(0.95, 1.05), 1.0, rng.uniform(0.95, 1.05)])
        self.background_f = img
        self.background = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        self.vignetting = vig.astype(np.float32)
        self.water_mask = wet

    def _wet_albedo(self, mott: np.ndarray, fine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Albedo (BGR, frame-sized) of the floor and under-water walls, and the base colour.

        Tiles with grout (or a plain painted liner) in the look's colours, mottled by
        ``mott`` and ``fine``; floor: u = X, v = Y; walls: u = perimeter coordinate,
        v = depth.
        """
        rng = self.rng
        k, hit, fp = self.kind, self.hit, self.footprint
        X, Y, Z = hit[..., 0], hit[..., 1], hit[..., 2]
        blue = self.look == "colour_on_blue"
        wall_u = self.along
        wall_v = np.where(k == FLOOR, Y, Z)
        if blue:
            tile = rng.choice([0.10, 0.125, 0.15])
            grout_w = rng.uniform(0.004, 0.007)
            base = np.array([rng.uniform(205, 240), rng.uniform(150, 185), rng.uniform(55, 95)])
            grout_col = np.array([215, 210, 195]) * rng.uniform(0.85, 1.0)
        else:
            tile = rng.choice([0.0, 0.30, 0.25])  # 0: painted liner with a grid, no tiles
            grout_w = rng.uniform(0.003, 0.005)
            g = rng.uniform(205, 230)
            base = np.array(
                [g + rng.uniform(-4, 6), g + rng.uniform(-3, 3), g + rng.uniform(-6, 4)]
            )
            grout_col = base * 0.78
        # floor: u = X, v = Y; walls: u = perimeter coordinate, v = depth
        U = np.where(k == FLOOR, X, wall_u)
        V = np.where(k == FLOOR, Y, wall_v)
        albedo = np.empty((self.H, self.W, 3), np.float32)
        if tile > 0:
            ix, iy = np.floor(U / tile), np.floor(V / tile)
            jit = _hash01(ix, iy, 7) - 0.5
            tile_col = (
                base[None, None, :]
                * (1.0 + 0.10 * jit[..., None])
                * (
                    1.0
                    + 0.04 * (_hash01(ix, iy, 11)[..., None] - 0.5) * np.array([1.0, -0.5, -1.0])
                )
            )
            grout = np.maximum(_line_cov(U, tile, grout_w, fp), _line_cov(V, tile, grout_w, fp))
            albedo[:] = tile_col * (1 - grout[..., None]) + grout_col * grout[..., None]
        else:
            albedo[:] = base
        albedo *= (1.0 + 0.05 * mott + 0.015 * fine)[..., None]
        return albedo, base

    def _floor_marks(self, albedo: np.ndarray) -> np.ndarray:
        """``albedo`` with the floor's markings: a measuring grid and stains on a light
        liner, sometimes dark pool lanes on blue tiles."""
        rng = self.rng
        k, hit, fp = self.kind, self.hit, self.footprint
        X, Y = hit[..., 0], hit[..., 1]
        L, Wd = self.camera.tank_size_m
        blue = self.look == "colour_on_blue"
        if not blue:
            # painted / taped measuring grid, every 0.5 m (or 1 m), dark grey or blue
            period = rng.choice([0.5, 1.0])
            lw = rng.uniform(0.008, 0.015)
            col = rng.choice([0, 1])
            line_col = np.array([70, 70, 75]) if col == 0 else np.array([140, 80, 40])
            gl = np.maximum(_line_cov(X, period, lw, fp), _line_cov(Y, period, lw, fp))
            gl = gl * (k == FLOOR)
            albedo = albedo * (1 - gl[..., None]) + line_col * gl[..., None]
            # stains and drain marks
            stain = np.clip(_value_noise(rng, X, Y, 0.6) - 1.2, 0, None)
            albedo *= (1.0 - 0.18 * stain)[..., None]
        else:
            if rng.uniform() < 0.3:
                # dark lane markings along x, as in a pool
                lane_w = rng.uniform(0.15, 0.25)
                lanes = 0.0
                for yc in (Wd / 3, 2 * Wd / 3):
                    lanes = np.maximum(
                        lanes,
                        np.clip((lane_w / 2 - np.abs(Y - yc)) / np.maximum(fp, 1e-6) + 0.5, 0, 1)
                        * np.clip((np.minimum(X - 0.6, L - 0.6 - X)) / np.maximum(fp, 1e-6), 0, 1),
                    )
                lanes = lanes * (k == FLOOR)
                lane_col = np.array([150, 80, 25])
                albedo = albedo * (1 - lanes[..., None]) + lane_col * lanes[..., None]
        return albedo

    def _underwater(self, albedo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colour of the surfaces under water and their mask (floor and wet walls).

        Ceiling lights as broad pools (walls get grazing light), then the water's
        attenuation on the way down and up and its in-scattered colour.
        """
        rng = self.rng
        k, hit = self.kind, self.hit
        X, Y, Z = hit[..., 0], hit[..., 1], hit[..., 2]
        L, Wd = self.camera.tank_size_m
        blue = self.look == "colour_on_blue"
        # illumination: ceiling lights as broad pools, walls get grazing light
        n_l = rng.integers(2, 5)
        illum = np.full(X.shape, 0.55, np.float32)
        for _ in range(n_l):
            lx, ly = rng.uniform(0.3, L - 0.3), rng.uniform(0.3, Wd - 0.3)
            s = rng.uniform(1.2, 2.5)
            illum += (
                rng.uniform(0.25, 0.5) * np.exp(-((X - lx) ** 2 + (Y - ly) ** 2) / (2 * s * s))
            ).astype(np.float32)
        illum /= np.percentile(illum[k == FLOOR], 60) if np.any(k == FLOOR) else 1.0
        wet = (k == FLOOR) | (k == WALL_WET)
        illum = np.where(k == WALL_WET, illum * 0.72, illum)
        # water: attenuation on the way down and up, and in-scatter of the water colour
        if blue:
            alpha = np.array([0.05, 0.12, 0.55])  # B, G, R absorption per metre (red goes first)
            water_col = np.array([150, 110, 40])
        else:
            alpha = np.array([0.03, 0.05, 0.12])
            water_col = np.array([150, 150, 140])
        trip = self.path + np.maximum(-Z, 0.0)
        T = np.exp(-alpha[None, None, :] * trip[..., None])
        scat = 1.0 - np.exp(-0.25 * self.path)[..., None]
        under = albedo * illum[..., None] * T
        under = under * (1 - 0.5 * scat) + water_col * 0.5 * scat
        return under, wet

    def _dry_surfaces(self, img: np.ndarray, base: np.ndarray, mott: np.ndarray,
                      fine: np.ndarray) -> None:
        """Paint the dry wall above the waterline, the rim and the lab floor into ``img``.

        The lab floor is concrete with a contact shadow next to the tank's outer wall and
        yellow-black safety tape around the tank.
        """
        rng = self.rng
        k, hit, fp = self.kind, self.hit, self.footprint
        X, Y = hit[..., 0], hit[..., 1]
        L, Wd = self.camera.tank_size_m
        blue = self.look == "colour_on_blue"
        if blue:
            dry_col = base * 1.05
            rim_col = np.array([225, 225, 220]) * rng.uniform(0.85, 1.0)  # white coping
        else:
            dry_col = base * 0.95
            rim_col = np.array(rng.choice([[170, 165, 160], [120, 120, 125], [200, 200, 205]]))
        m = k == WALL_DRY
        img[m] = (dry_col * (0.75 + 0.05 * mott[..., None]))[m]
        m = k == RIM
        img[m] = (rim_col * (1.0 + 0.04 * mott[..., None] + 0.03 * fine[..., None]))[m]
        m = k == LAB
        concrete = np.array([rng.uniform(95, 130)] * 3) + np.array(
            [rng.uniform(-5, 5), 0, rng.uniform(-5, 5)]
        )
        # contact shadow next to the tank's outer wall
        dist_out = np.maximum.reduce([-X, X - L, -Y, Y - Wd]) - self.tank.wall_thickness
        ao = 1.0 - 0.45 * np.exp(-np.maximum(dist_out, 0) / 0.08)
        lab_img = concrete * (1.0 + 0.10 * mott[..., None] + 0.06 * fine[..., None]) * ao[..., None]
        # yellow-black safety tape around the tank
        tape_d = 0.25
        tape = np.clip((0.025 - np.abs(dist_out - tape_d)) / np.maximum(fp, 1e-6) + 0.5, 0, 1)
        stripes = (np.floor((X + Y) / 0.08) % 2).astype(np.float32)
        tape_col = np.where(
            stripes[..., None] > 0, np.array([30, 200, 230]), np.array([25, 25, 25])
        )
        lab_img = lab_img * (1 - tape[..., None]) + tape_col * tape[..., None] * ao[..., None]
        img[m] = lab_img[m]

    # ---- caustics ------------------------------------------------------------------
    def _caustic_setup(self, strength: float) -> None:
        rng = self.rng
        ds = self.ds
        h, w = -(-self.H // ds), -(-self.W // ds)
        self.lo_shape = (h, w)
        # low-res sample of the hit coordinates at the centres of the ds x ds blocks
        iv = np.minimum(np.arange(h) * ds + ds // 2, self.H - 1)
        iu = np.minimum(np.arange(w) * ds + ds // 2, self.W - 1)
        hit = self.hit[iv][:, iu]
        kind = self.kind[iv][:, iu]
        # caustic sheet coordinates: the floor at (x, y); the under-water walls unrolled
        # below it at (along, W + 1 + 1.6 * depth), so one world grid holds both
        L, Wd = self.camera.tank_size_m
        along = self.along[iv][:, iu]
        cx = np.where(kind == FLOOR, hit[..., 0], along)
        cy = np.where(kind == FLOOR, hit[..., 1], Wd + 1.0 + 1.6 * np.maximum(-hit[..., 2], 0))
        blue = self.look == "colour_on_blue"
        amp = (rng.uniform(0.6, 0.9) if blue else rng.uniform(0.12, 0.3)) * strength
        gain = np.where(kind == FLOOR, 1.0, np.where(kind == WALL_WET, 0.45, 0.0)).astype(
            np.float32
        )
        path = self.path[iv][:, iu]
        gain *= np.exp(-0.6 * np.maximum(path - self.tank.water_depth, 0))
        # caustics are patchy: stronger where the surface is rougher / the light brighter
        patch = _value_noise(rng, hit[..., 0], hit[..., 1], 0.9)
        gain *= np.clip(0.75 + 0.3 * patch, 0.3, 1.3)
        self.caustic_gain = (amp * gain).astype(np.float32)
        # random fields on a world grid (1 cm, 2 cm for small frames)
        cell = 0.01 if self.m_per_px < 0.008 else 0.02
        lam = rng.uniform(0.24, 0.36) if blue else rng.uniform(0.22, 0.34)
        k0 = 2 * np.pi / lam
        margin = 0.5
        nx = int((max(L, Wd) + 2 * margin) / cell)
        ny = int((Wd + 2.5 + 2 * margin) / cell)
        mx = ((cx + margin) / cell).astype(np.float32)
        my = ((cy + margin) / cell).astype(np.float32)
        self.n_pairs = 3
        fields = np.empty((2, 2 * self.n_pairs, h, w), np.float32)
        for net in range(2):
            for j in range(2 * self.n_pairs):
                f = _band_limited_field(rng, (ny, nx), cell, k0, 0.35 * k0)
                fields[net, j] = cv2.remap(
                    f, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
                )
        fields /= math.sqrt(self.n_pairs)
        self.caustic_fields = fields
        base_hz = rng.uniform(0.12, 0.25) if blue else rng.uniform(0.06, 0.15)
        self.caustic_omega = (
            2 * np.pi * base_hz * rng.uniform(0.6, 1.6, (2, self.n_pairs))
        ).astype(np.float32)
        self.caustic_phase = rng.uniform(0, 2 * np.pi, (2, self.n_pairs)).astype(np.float32)
        self.caustic_width = 0.22
        # mean of exp(-(f/w)^2) for f ~ N(0,1): keeps the floor's average brightness
        self._caustic_mean = 2.0 * self.caustic_width / math.sqrt(self.caustic_width**2 + 2.0)

    def drift(self, t: float) -> float:
        """Slow global lighting gain at time t (mains lights, clouds through a window)."""
        a = self.lighting_drift
        p = self._drift_phase
        return float(
            1.0
            + a * math.sin(2 * np.pi * t / 23.0 + p[0])
            + 0.4 * a * math.sin(2 * np.pi * t / 7.1 + p[1])
            + 0.1 * a * math.sin(2 * np.pi * t * 1.3 + p[2])
        )

    def caustic(self, t: float) -> np.ndarray:
        """Caustic web at time t on the low-res grid, >= 0, (h, w) float32.

        Each of two networks is ``exp(-(f / w)^2)`` of a morphing unit random field f:
        bright thin lines where f crosses zero, dark cells between.
        """
        out = np.zeros(self.lo_shape, np.float32)
        f = np.empty(self.lo_shape, np.float32)
        wdt = -1.0 / self.caustic_width**2
        for net in range(2):
            f[:] = 0.0
            for j in range(self.n_pairs):
                ph = float(self.caustic_omega[net, j] * t + self.caustic_phase[net, j])
                cv2.scaleAdd(self.caustic_fields[net, 2 * j], math.cos(ph), f, dst=f)
                cv2.scaleAdd(self.caustic_fields[net, 2 * j + 1], math.sin(ph), f, dst=f)
            cv2.multiply(f, f, dst=f, scale=wdt)
            np.exp(f, out=f)  # (cv2.exp is 5x slower here)
            out += f
        return out

    def light_lo(self, t: float) -> np.ndarray:
        """Multiplicative light at time t on the low-res grid: drift x (1 + caustics)."""
        c = self.caustic(t)
        c -= self._caustic_mean
        c *= self.caustic_gain
        c += 1.0
        c *= self.drift(t)
        return c

    # ---- glare ---------------------------------------------------------------------
    def _glare_setup(self, strength: float) -> None:
        rng = self.rng
        cam = self.camera
        blue = self.look == "colour_on_blue"
        self.glares: list[_Glare] = []
        if strength <= 0:
            return
        n = int(rng.integers(2, 5)) if blue else int(rng.integers(1, 3))
        C = cam.centre
        s_px = cam.width / 1280.0
        L, Wd = cam.tank_size_m
        ds = _GLARE_DS
        for _ in range(n):
            # a ceiling light at height zl above the water; its mirror image -zl is seen
            # where the camera ray hits the surface: S = C + (M - C) Cz / (Cz + zl)
            zl = C[2] + rng.uniform(0.3, 1.5)
            for _try in range(20):
                lxy = C[:2] + rng.uniform(-1, 1, 2) * np.array([L, Wd]) * 0.9
                sxy = C[:2] + (lxy - C[:2]) * C[2] / (C[2] + zl)
                if 0.3 < sxy[0] < L - 0.3 and 0.3 < sxy[1] < Wd - 0.3:
                    break
            uv = cam.project_xy(sxy[None, :])[0]
            # size: a fixture (0.3-1.2 m) seen at distance Cz + zl, spread by ripples
            long_m = rng.uniform(0.3, 1.2)
            aspect = rng.uniform(1.0, 3.5) if long_m > 0.5 else rng.uniform(1.0, 1.5)
            a = max(3.0, long_m * cam.fx / (C[2] + zl) * (1.0 if blue else 0.6))
            b = max(2.5, a / aspect)
            if rng.uniform() < 0.3:
                ang = rng.uniform(0, np.pi)
            else:  # fixtures aligned with the room
                ang = rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.05)
            r = 2.0 * a
            x0 = int(max(0, np.floor(uv[0] - r)))
            x1 = int(min(cam.width, np.ceil(uv[0] + r)))
            y0 = int(max(0, np.floor(uv[1] - r)))
            y1 = int(min(cam.height, np.ceil(uv[1] + r)))
            if x1 - x0 < 2 * ds or y1 - y0 < 2 * ds:
                continue
            hh, ww = y1 - y0, x1 - x0
            h2, w2 = -(-hh // ds), -(-ww // ds)
            # low-res grid: cell centres in frame pixels
            yy, xx = np.mgrid[0:h2, 0:w2].astype(np.float32)
            xx = x0 + (xx + 0.5) * (ww / w2) - 0.5
            yy = y0 + (yy + 0.5) * (hh / h2) - 0.5
            dx, dy = xx - uv[0], yy - uv[1]
            ca, sa = math.cos(ang), math.sin(ang)
            p = (dx * ca + dy * sa) / a
            q = (-dx * sa + dy * ca) / b
            rr = p * p + q * q
            # reflections exist only on the water surface (not on the rim or lab floor)
            wm = cv2.resize(self.water_mask[y0:y1, x0:x1].astype(np.float32), (w2, h2),
                            interpolation=cv2.INTER_AREA)  # fmt: skip
            env = np.exp(-0.5 * (rr / 1.2) ** 1.5).astype(np.float32) * wm  # glitter spread
            core = np.exp(-((rr / 0.35) ** 2.0)).astype(np.float32) * wm  # the lamp's image
            J = 2
            fields = np.empty((2 * J, h2, w2), np.float32)
            feat = max(1.0, 4.5 * s_px / ds)  # ripple facets: a few px
            for j in range(2 * J):
                g = rng.standard_normal((int(h2 / feat) + 3, int(w2 / feat) + 3)).astype(np.float32)
                g = cv2.resize(g, (w2, h2), interpolation=cv2.INTER_CUBIC)
                fields[j] = g / (g.std() + 1e-9) / math.sqrt(J)
            warm = rng.uniform(-0.08, 0.08)
            colour = np.array([1.0 - warm, 1.0, 1.0 + warm], np.float32)
            peak = (rng.uniform(200, 320) if blue else rng.uniform(90, 170)) * strength
            omegas = (2 * np.pi * rng.uniform(0.8, 2.0, J)).astype(np.float32)
            core_gain = 1.2 if blue else 0.6
            self.glares.append(
                _Glare(x0, y0, (hh, ww), env, core * core_gain, fields, omegas, colour, float(peak))
            )

    def apply_glare(self, frame: np.ndarray, t: float) -> None:
        """Add the shimmering glare patches to ``frame`` (H, W, 3 uint8) in place."""
        for g in self.glares:
            f = np.zeros(g.envelope.shape, np.float32)
            for j in range(len(g.omegas)):
                ph = float(g.omegas[j] * t)
                f += math.cos(ph) * g.fields[2 * j]
                f += math.sin(ph) * g.fields[2 * j + 1]
            # bright fragments where the rippled surface tilts the lamp into the lens
            f -= 0.45
            f *= 1.3
            np.clip(f, 0.0, 1.0, out=f)
            f *= f
            f *= g.envelope
            f += g.core
            # tinted per channel at low resolution, saturating at 255 (blown out)
            add = cv2.merge([cv2.convertScaleAbs(f, alpha=g.peak * float(c)) for c in g.colour])
            hh, ww = g.size
            add = cv2.resize(add, (ww, hh), interpolation=cv2.INTER_LINEAR)
            roi = frame[g.y0 : g.y0 + hh, g.x0 : g.x0 + ww]
            roi[...] = cv2.add(roi, add)

    def glare_mask(self, threshold: float = 0.25) -> np.ndarray:
        """Boolean (H, W) map of where glare can appear (for tests and scoring)."""
        m = np.zeros((self.H, self.W), bool)
        for g in self.glares:
            hh, ww = g.size
            env = cv2.resize(g.envelope, (ww, hh), interpolation=cv2.INTER_LINEAR)
            m[g.y0 : g.y0 + hh, g.x0 : g.x0 + ww] |= env > threshold
        return m
