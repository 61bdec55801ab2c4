"""Frames of the virtual tank: the robot fish drawn through the true camera over a :class:`Scene`.

Per frame (~5-6 ms at 1280x1024 on one core, i.e. ~170 frames/s without contention):

1. light and sensor noise: the scene's low-resolution caustic x drift gain, upsampled
   once with ``cv2.resize`` onto the interleaved (H, 3W) view of the frame (a reused
   buffer: a fresh 4 MB array per step costs more in page faults than the arithmetic)
   and applied by one ``cv2.multiply`` to one of a bank of noisy copies of the uint8
   background (shot + read noise baked in; each block of frames uses every copy once,
   in an order drawn per block: no noise arithmetic over the frame); only the box the
   caustics reach (~70 % of the frame) is upsampled, the rest is scaled by the drift;
2. shadow: the fish outline moved along the light direction onto the floor (refracted
   projection), filled, blurred (penumbra) and darkening the floor, on a small ROI;
3. fish: the outline (~90 vertices) at ``n_subframes`` instants over the exposure,
   projected with ``cv2.projectPoints`` (lens distortion applied to every vertex); the
   silhouette is filled 4x supersampled on the fish's ROI and area-averaged (exact
   coverage, ~0.02 px centroid error), the sub-frames averaged -- motion blur by
   sub-frame integration; colours (body / fin share, the shell's highlight) come from
   cheap 1x ``cv2.LINE_AA`` fills; caustics also light the fish's top (weaker);
   the fish carries the frame's noise too;
4. glare: the scene's shimmering reflections of the ceiling lights, over everything
   (saturating at 255, blown out like a sensor's highlights).

Compression artefacts come from the writer (:mod:`pipeline.synth.video`).

Times: frame ``i`` of :func:`render_trial` is exposed over
``[t_i - exposure/2, t_i + exposure/2]`` with ``t_i = t_first + i / fps``, so the blurred
silhouette is centred on the truth at ``t_i``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import cv2
import numpy as np
import pandas as pd

from pipeline.camera import PinholeCamera, calibration_round_trip_error, depth_to_surface
from pipeline.model.params import BodyParams
from pipeline.robot.description import RobotDescription
from pipeline.synth.fish_shape import FishShape, fish_outline, polygon_centroid, robot_parts
from pipeline.synth.outline_variant import outline_variant
from pipeline.synth.scene import LOOKS, Scene, TankGeometry, camera_fingerprint

POSE_COLUMNS: tuple[str, ...] = ("x0", "y0", "theta0", "phi1", "phi2", "phi3")

_SHIFT = 4  # fillPoly fixed-point bits: 1/16 px vertex precision
_ONE = 1 << _SHIFT

# fish colours (BGR) per look
_COLOURS_BLUE = {
    "red": (40, 45, 205),
    "orange": (30, 120, 240),
    "yellow": (40, 200, 240),
}


#: built scenes with their noise banks, per process: every trial of a recording session
#: (same camera, tank, look and scene seed) reuses one, so a worker pays the ~1.5-2 s of
#: shading, caustic fields and noise bank once per session instead of once per trial.
_SCENE_CACHE: dict[tuple, tuple[Scene, list[np.ndarray]]] = {}
_SCENE_CACHE_SIZE = 4  # >= both looks of a session (~60 MB each at 1280x1024)
_N_BANK = 8  # noisy copies of the background per scene


def _freeze(obj: object) -> None:
    """Make every array attribute of a shared scene read-only (it is never modified)."""
    for v in vars(obj).values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)


def _fish_colours(look: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, str]:
    """Body colour, fin colour (BGR float) and a name, varied per seed."""
    if look == "dark_on_light":
        g = rng.uniform(28, 55)
        body = np.array([g + rng.uniform(0, 6), g, g - rng.uniform(0, 4)])
        fin = body * rng.uniform(0.45, 0.8)
        return body, fin, "dark"
    name = str(rng.choice(list(_COLOURS_BLUE)))
    body = np.array(_COLOURS_BLUE[name], float) * rng.uniform(0.85, 1.05)
    # fins are often a darker or black plastic plate
    fin = body * 0.55 if rng.uniform() < 0.6 else np.array([30.0, 30.0, 32.0])
    return body, fin, name


class Renderer:
    """Renders the robot fish in the virtual tank.

    Parameters
    ----------
    camera
        the true camera (frame size, lens, pose).
    look : keyword-only
        ``"dark_on_light"`` or ``"colour_on_blue"``.
    seed : keyword-only
        seeds the fish colours, the shadow direction and the per-frame noise choice, and
        the scene when ``scene_seed`` is None.
    scene_seed : keyword-only
        seeds the scene (tank textures, lights, caustic and glare fields, noise bank):
        the trials of one recording session share it (and the built scene is cached per
        process); None = ``seed``.
    time_offset : keyword-only
        lab-clock time (s) of the trial's t = 0: the shared tank's caustics, glare and
        light drift are at a different phase in each trial.
    swim_depth_m : keyword-only
        depth of the fish's top below the water surface (0: at the surface).
    n_subframes : keyword-only
        sub-frame instants per exposure (motion blur); 1 disables blur.
    noise : keyword-only
        sensor noise scale (0 = noise-free; 1 = a typical lab camera).
    shadow : keyword-only
        shadow darkness on the floor (0 = no shadow); None = the look's default.
    caustic_strength, glare_strength, lighting_drift : keyword-only
        passed to :class:`Scene`.
    fish_caustic : keyword-only
        fraction of the floor's caustic modulation that also lights the fish's top.
    body, shape, tank : keyword-only
        link geometry and outline geometry overriding the ``robot``'s, and tank build.
    robot : keyword-only
        the robot's description (default: the shipped paper robot), or its dict.
    outline : keyword-only
        ``"nominal"`` draws the robot's outline; another name of
        :data:`pipeline.synth.outline_variant.OUTLINE_VARIANTS` draws that variant of it
        (other link widths, nose, fin and colours) over the same kinematics: what a
        tracker given the nominal description meets on a real robot.
    """

    def __init__(
        self,
        camera: PinholeCamera,
        *,
        look: str = "dark_on_light",
        seed: int = 0,
        scene_seed: int | None = None,
        time_offset: float = 0.0,
        swim_depth_m: float = 0.0,
        n_subframes: int = 4,
        noise: float = 1.0,
        shadow: float | None = None,
        caustic_strength: float = 1.0,
        glare_strength: float = 1.0,
        lighting_drift: float = 0.02,
        fish_caustic: float = 0.3,
        body: BodyParams | None = None,
        shape: FishShape | None = None,
        tank: TankGeometry | None = None,
        robot: RobotDescription | dict | None = None,
        outline: str = "nominal",
    ) -> None:
        if look not in LOOKS:
            raise ValueError(f"look must be one of {LOOKS}, got {look!r}")
        if n_subframes < 1:
            raise ValueError("n_subframes must be >= 1")
        self.camera = camera
        self.look = look
        self.seed = int(seed)
        self.swim_depth_m = float(swim_depth_m)
        self.n_subframes = int(n_subframes)
        self.shape, self.body = robot_parts(robot, shape, body)
        variant = outline_variant(outline)
        self.outline = str(outline)
        if variant is not None:
            self.shape = variant.shape(self.shape, self.body)
        self.scene_seed = self.seed if scene_seed is None else int(scene_seed)
        self.time_offset = float(time_offset)
        self.W, self.H = camera.width, camera.height
        self.noise_level = float(noise)
        tank = tank or TankGeometry()
        key = (camera_fingerprint(camera, tank), look, self.scene_seed, float(caustic_strength),
               float(glare_strength), float(lighting_drift), self.noise_level)  # fmt: skip
        cached = _SCENE_CACHE.get(key)
        if cached is None:
            scene = Scene(
                camera,
                look=look,
                seed=self.scene_seed,
                tank=tank,
                caustic_strength=caustic_strength,
                glare_strength=glare_strength,
                lighting_drift=lighting_drift,
            )
            cached = (scene, self._noise_bank(scene, self.noise_level))
            _freeze(scene)
            for g in scene.glares:
                _freeze(g)
            if len(_SCENE_CACHE) >= _SCENE_CACHE_SIZE:
                _SCENE_CACHE.pop(next(iter(_SCENE_CACHE)))
            _SCENE_CACHE[key] = cached
        self.scene, self._bank = cached
        rng = np.random.default_rng([self.seed, 0xF15])
        self.body_colour, self.fin_colour, self.colour_name = _fish_colours(look, rng)
        colours = None if variant is None else variant.colours(look, seed)
        if colours is not None:  # after the nominal draws: the rng's later draws are kept
            self.body_colour, self.fin_colour, self.colour_name = colours
        self.fin_alpha = rng.uniform(0.85, 0.97)
        self.fish_caustic = float(fish_caustic)
        # shadow: light from slightly off vertical; the shadow falls on the floor at depth D
        self.shadow = (
            (0.32 if look == "dark_on_light" else 0.45) if shadow is None else float(shadow)
        )
        az = rng.uniform(0, 2 * np.pi)
        tilt = math.radians(rng.uniform(5, 14))
        depth_below = self.scene.tank.water_depth - self.swim_depth_m
        self.shadow_offset = (
            depth_below * math.tan(tilt) / 1.333 * np.array([math.cos(az), math.sin(az)])
        )
        self.shadow_sigma_px = max(1.0, 0.02 / self.scene.m_per_px)
        # water between the fish and the surface tints it (only for swim_depth > 0)
        if self.swim_depth_m > 0:
            att = np.exp(-np.array([0.1, 0.3, 1.2]) * 2 * self.swim_depth_m)
            self.body_colour = self.body_colour * att + np.array([150, 110, 40]) * (1 - att) * 0.4
            self.fin_colour = self.fin_colour * att + np.array([150, 110, 40]) * (1 - att) * 0.4
        self.optics_sigma = 0.55 * camera.width / 1280.0  # lens/demosaic blur of the edges
        self._body_colour32 = self.body_colour.astype(np.float32)
        self._fin_colour32 = self.fin_colour.astype(np.float32)
        self._bg = self.scene.background
        self._light_full: np.ndarray | None = None
        self._surface_tables: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._lit_box = self._caustic_box()

    def _caustic_box(self) -> tuple[int, int, int, int, int, int] | None:
        """Low-resolution box (y0, y1, x0, x1) outside which the light is uniform, and a
        cell (y, x) of that uniform light.

        Caustics reach only the floor and the under-water walls (gain 0 elsewhere: the
        light there is the global drift alone), ~70 % of the frame.  The box keeps a
        2-cell margin of uniform light, so upsampling just the box gives the same pixels
        as upsampling the whole map; the rest of the frame is scaled by the drift.  None
        (whole frame) when the frame size is not a multiple of the caustic grid's cell.
        """
        sc = self.scene
        ds = sc.ds
        h, w = sc.lo_shape
        if self.H != h * ds or self.W != w * ds:
            return None
        ys, xs = np.nonzero(sc.caustic_gain != 0)
        if ys.size == 0:
            return None
        y0, y1 = max(0, int(ys.min()) - 2), min(h, int(ys.max()) + 3)
        x0, x1 = max(0, int(xs.min()) - 2), min(w, int(xs.max()) + 3)
        if (y1 - y0) * (x1 - x0) > 0.9 * h * w:
            return None
        uy, ux = np.argwhere(sc.caustic_gain == 0)[0]
        return y0, y1, x0, x1, int(uy), int(ux)

    # ---- noise ---------------------------------------------------------------------
    def _noise_bank(self, scene: Scene, level: float) -> list[np.ndarray]:
        """Noisy copies of the background of ``scene``: shot + read noise, baked in.

        The noise std follows the static background's brightness (shot noise) plus a read
        floor.  Baking it into ``_N_BANK`` copies of the background makes the per-frame
        light pass (background x caustic light) also the noise pass: no separate noise
        arithmetic over the frame.  The light then scales the noise with the brightness
        (within the caustics' +-50 %), as a sensor's does; the fish gets the same
        frame's noise on its ROI (:meth:`_draw_fish`).  Without noise the bank is the
        clean background alone.
        """
        bg = scene.background
        if level <= 0:
            return [bg.reshape(self.H, 3 * self.W)]
        rng = np.random.default_rng([self.scene_seed, 0x901])
        read, gain = 1.6, 0.035  # DN and DN per DN: sigma = sqrt(read^2 + gain * I)
        gray = cv2.cvtColor(bg, cv2.COLOR_BGR2GRAY).astype(np.float32)
        sigma = level * np.sqrt(read**2 + gain * gray)
        sigma3 = cv2.merge([sigma, sigma, sigma])
        bg_f = bg.astype(np.float32)
        # demosaicing correlates neighbouring pixels (the blur) and channels a little:
        # z + 0.35 mean(z) over the channels, as one 3x3 colour transform
        mix = (1.6 * (np.eye(3) + 0.35 / 3.0)).astype(np.float32)
        bank = []
        for _ in range(_N_BANK):
            z = rng.standard_normal(bg.shape, dtype=np.float32)
            z = cv2.transform(cv2.GaussianBlur(z, (3, 3), 0.5), mix)
            cv2.multiply(z, sigma3, dst=z)
            # background + noise, rounded and saturated to uint8 in one pass
            noisy = cv2.add(bg_f, z, dtype=cv2.CV_8U).reshape(self.H, 3 * self.W)
            noisy.setflags(write=False)
            bank.append(noisy)
        return bank

    def _bank_index(self, frame_index: int) -> int:
        """Noise copy of a frame: every block of ``_N_BANK`` frames uses each copy once,
        in an order drawn per block, so consecutive frames almost never share noise and a
        frame's noise depends only on its index."""
        n = len(self._bank)
        if n == 1:
            return 0
        block, pos = divmod(int(frame_index), n)
        return int(np.random.default_rng([self.seed, 0xF4A, block]).permutation(n)[pos])

    # ---- geometry ------------------------------------------------------------------
    def _to_surface(self, xy: np.ndarray, depth: float) -> np.ndarray:
        """Where the camera rays of points (..., 2) at ``depth`` below it cross the surface.

        Refraction at the flat surface moves a point radially towards the camera's nadir
        by a factor of its radius alone: the factor is tabulated once per depth by
        :func:`~pipeline.camera.depth_to_surface` (Newton's method) and interpolated
        (error < 1e-6 m), instead of 8 Newton steps on every frame's vertices.
        """
        if depth <= 0:
            return xy
        table = self._surface_tables.get(depth)
        cam = self.camera
        c = cam.centre[:2]
        if table is None:
            r = np.linspace(1e-3, 30.0, 6000)  # 5 mm steps, beyond any tank corner
            s = depth_to_surface(c + np.c_[r, np.zeros_like(r)], cam.centre, depth,
                                 cam.refractive_index)  # fmt: skip
            table = (r, (s[:, 0] - c[0]) / r)
            self._surface_tables[depth] = table
        d = xy - c
        scale = np.interp(np.hypot(d[..., 0], d[..., 1]), *table)
        return c + d * scale[..., None]

    def project_outlines(self, poses: np.ndarray) -> dict[str, np.ndarray]:
        """Raw-pixel outlines for poses (S, 6) = x0, y0, theta0, phi1, phi2, phi3.

        Returns ``body``, ``fin``, ``spine``, ``head`` of shape (S, k, 2) and ``shadow_body``,
        ``shadow_fin`` for the middle instant, (1, k, 2).
        """
        poses = np.atleast_2d(np.asarray(poses, float))
        o = fish_outline(*poses.T, shape=self.shape, body=self.body)
        keys = ["body", "fin", "spine", "head"]
        parts = [o[k] for k in keys]
        if self.shadow > 0:
            mid = len(poses) // 2
            keys += ["shadow_body", "shadow_fin"]
            parts += [o[k][mid : mid + 1] + self.shadow_offset for k in ("body", "fin")]
        # everything as seen on the surface plane (z = 0), then one lens projection
        surf = [self._to_surface(p, self.swim_depth_m) for p in parts[:4]]
        depth = self.scene.tank.water_depth
        surf += [self._to_surface(p, depth) for p in parts[4:]]
        flat = np.concatenate([p.reshape(-1, 2) for p in surf])
        uv = self.camera.project(np.c_[flat, np.zeros(len(flat))], refract=False)
        out: dict[str, np.ndarray] = {}
        i = 0
        for k, p in zip(keys, surf, strict=True):
            n = p.shape[0] * p.shape[1]
            out[k] = uv[i : i + n].reshape(p.shape[0], p.shape[1], 2)
            i += n
        return out

    # ---- rasterisation -------------------------------------------------------------
    @staticmethod
    def _roi(
        polys: Sequence[np.ndarray], W: int, H: int, margin: int
    ) -> tuple[int, int, int, int] | None:
        allp = np.concatenate([p.reshape(-1, 2) for p in polys])
        x0 = max(0, int(math.floor(allp[:, 0].min())) - margin)
        y0 = max(0, int(math.floor(allp[:, 1].min())) - margin)
        x1 = min(W, int(math.ceil(allp[:, 0].max())) + margin + 1)
        y1 = min(H, int(math.ceil(allp[:, 1].max())) + margin + 1)
        if x1 - x0 < 1 or y1 - y0 < 1:
            return None
        return x0, y0, x1, y1

    @staticmethod
    def coverage(
        polys: Sequence[Sequence[np.ndarray]] | np.ndarray,
        origin: tuple[int, int],
        size: tuple[int, int],
        *,
        supersample: int = 4,
    ) -> np.ndarray:
        """Mean area coverage (float32, 0..1) of polygons on an ROI, sub-pixel exact.

        Parameters
        ----------
        polys
            one group per sub-frame instant: a list of (k, 2) polygons whose union is
            the silhouette at that instant (an (S, k, 2) array = one polygon per group).
        origin, size
            ROI top-left (x0, y0) in frame pixels and (h, w).
        supersample : keyword-only
            the ROI is filled (no anti-aliasing) at this factor and area-averaged down:
            centroid errors ~0.02 px.  ``cv2.LINE_AA`` at 1x is cheaper but biased (the
            edges grow ~0.5 px and the vertical position is quantised: up to 0.5 px
            centroid error), so it is used only for colours, never for the silhouette.

        Notes
        -----
        Pixel centres are at integer coordinates (OpenCV convention): frame pixel i covers
        [i - 1/2, i + 1/2]; vertices are kept to 1/16 of a supersampled pixel.
        """
        h, w = size
        ss = int(supersample)
        acc = np.zeros((h, w), np.float32)
        big = np.empty((h * ss, w * ss), np.uint8)
        off = np.array(origin, float)
        groups = [[g] for g in polys] if isinstance(polys, np.ndarray) else polys
        for group in groups:
            big[:] = 0
            for p in group:
                q = np.round(((p - off + 0.5) * ss - 0.5) * _ONE).astype(np.int32)
                cv2.fillPoly(big, [q], 255, lineType=cv2.LINE_8, shift=_SHIFT)
            acc += cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
        acc *= 1.0 / (255.0 * len(groups))
        return acc

    @staticmethod
    def coverage_aa(
        polys: np.ndarray, origin: tuple[int, int], size: tuple[int, int]
    ) -> np.ndarray:
        """Cheap anti-aliased coverage (1x ``cv2.LINE_AA``), mean over polygons (S, k, 2)."""
        h, w = size
        acc = np.zeros((h, w), np.float32)
        m = np.zeros((h, w), np.uint8)
        off = np.array(origin, float)
        for p in polys:
            m[:] = 0
            q = np.round((p - off) * _ONE).astype(np.int32)
            cv2.fillPoly(m, [q], 255, lineType=cv2.LINE_AA, shift=_SHIFT)
            acc += m
        acc *= 1.0 / (255.0 * len(polys))
        return acc

    # ---- frame ---------------------------------------------------------------------
    def render(
        self, t: float, poses: np.ndarray, *, frame_index: int = 0, out: np.ndarray | None = None
    ) -> np.ndarray:
        """One BGR uint8 frame at time ``t`` with the fish at ``poses`` (S, 6).

        Parameters
        ----------
        t
            frame time, s (drives caustics, glare shimmer, light drift).
        poses
            sub-frame poses over the exposure (one row = no motion blur); rows with NaN
            are skipped (no fish drawn when none is left).
        frame_index : keyword-only
            seeds the per-frame noise choice, so a frame is the same whatever order
            frames are rendered in.
        out : keyword-only
            (H, W, 3) uint8 array to write into (saves an allocation); default a new array.
        """
        sc = self.scene
        H, W = self.H, self.W
        if self._light_full is None:  # work buffer, reused frame to frame
            # (128 = unit light where the box leaves it unwritten: only the fish's
            # colour reads it there, and the fish swims in the water)
            self._light_full = np.full((H, 3 * W), 128, np.uint8)
        if out is None:
            out = np.empty((H, W, 3), np.uint8)
        t_lab = t + self.time_offset  # the shared tank's light runs on the lab clock
        light = sc.light_lo(t_lab)
        light_u8 = cv2.convertScaleAbs(light, alpha=128.0)
        noisy = self._bank[self._bank_index(frame_index)]
        out2d = out.reshape(H, 3 * W)
        box = self._lit_box
        if box is None:
            cv2.resize(light_u8, (3 * W, H), dst=self._light_full,
                       interpolation=cv2.INTER_LINEAR)  # fmt: skip
            # one pass: (background + sensor noise) x light, saturating
            cv2.multiply(noisy, self._light_full, dst=out2d, scale=1.0 / 128.0)
        else:
            ly0, ly1, lx0, lx1, uy, ux = box
            ds = sc.ds
            fy0, fy1, fx0, fx1 = ly0 * ds, ly1 * ds, 3 * ds * lx0, 3 * ds * lx1
            lit = self._light_full[fy0:fy1, fx0:fx1]
            cv2.resize(light_u8[ly0:ly1, lx0:lx1], (fx1 - fx0, fy1 - fy0), dst=lit,
                       interpolation=cv2.INTER_LINEAR)  # fmt: skip
            cv2.multiply(noisy[fy0:fy1, fx0:fx1], lit, dst=out2d[fy0:fy1, fx0:fx1],
                         scale=1.0 / 128.0)  # fmt: skip
            # outside: the uniform drift light (the same rounding as the light map's)
            gain = float(light_u8[uy, ux]) / 128.0
            for rows, cols in (
                (slice(0, fy0), slice(None)), (slice(fy1, H), slice(None)),
                (slice(fy0, fy1), slice(0, fx0)), (slice(fy0, fy1), slice(fx1, 3 * W)),
            ):  # fmt: skip
                if out2d[rows, cols].size:
                    cv2.convertScaleAbs(noisy[rows, cols], dst=out2d[rows, cols], alpha=gain)
        poses = np.atleast_2d(np.asarray(poses, float))
        poses = poses[np.all(np.isfinite(poses), axis=1)]
        if len(poses):
            self._draw_fish(out, self._light_full.reshape(H, W, 3), poses, noisy.reshape(H, W, 3))
        sc.apply_glare(out, t_lab)
        return out

    def _draw_fish(
        self, frame: np.ndarray, light3: np.ndarray, poses: np.ndarray, noisy: np.ndarray
    ) -> None:
        H, W = self.H, self.W
        px = self.project_outlines(poses)
        # --- soft shadow on the floor
        if self.shadow > 0:
            pad = int(3 * self.shadow_sigma_px) + 2
            r = self._roi([px["shadow_body"], px["shadow_fin"]], W, H, pad)
            if r is not None:
                x0, y0, x1, y1 = r
                m = np.zeros((y1 - y0, x1 - x0), np.uint8)
                for k in ("shadow_body", "shadow_fin"):
                    q = np.round((px[k][0] - [x0, y0]) * _ONE).astype(np.int32)
                    cv2.fillPoly(m, [q], 255, lineType=cv2.LINE_AA, shift=_SHIFT)
                s = cv2.GaussianBlur(m.astype(np.float32), (0, 0), self.shadow_sigma_px)
                # the floor is darkened, walls/rim/lab are not reached by the shadow here
                floorish = self.scene.water_mask[y0:y1, x0:x1]
                gain = 1.0 - (self.shadow / 255.0) * s * floorish
                roi = frame[y0:y1, x0:x1]
                roi[...] = (roi * gain[..., None]).astype(np.uint8)
        # --- the fish
        r = self._roi([px["body"], px["fin"]], W, H, 3)
        if r is None:
            return
        x0, y0, x1, y1 = r
        size = (y1 - y0, x1 - x0)
        S = len(poses)
        # silhouette (body U fin) with motion blur: exact coverage
        alpha = self.coverage([[px["body"][k], px["fin"][k]] for k in range(S)], (x0, y0), size)
        # which part of it is fin / body, for the colours: cheap AA coverage
        c_fin = self.coverage_aa(px["fin"], (x0, y0), size)
        c_body = self.coverage_aa(px["body"], (x0, y0), size)
        fin_w = c_fin * (1.0 - np.minimum(c_body, 1.0))
        fin_share = fin_w / np.maximum(fin_w + c_body, 1e-3)
        hl = self.coverage_aa(px["spine"][S // 2 : S // 2 + 1], (x0, y0), size)
        hl = cv2.GaussianBlur(hl, (0, 0), max(1.0, 2.0 * W / 1280.0))
        # translucent fin: less opaque where the silhouette is fin
        alpha *= 1.0 - (1.0 - self.fin_alpha) * fin_share
        if self.optics_sigma > 0.3:
            alpha = cv2.GaussianBlur(alpha, (0, 0), self.optics_sigma)
        # colour: the body with the shell's highlight, blended towards the fin colour
        # (float32 in place throughout: this runs every frame)
        hl3 = hl[..., None]
        col = self._body_colour32 * (1.0 + 0.35 * hl3)
        col += 30.0 * hl3 * hl3
        col += fin_share[..., None] * (self._fin_colour32 - col)
        # lit by the (weaker) caustics and vignetted like the floor
        fc = self.fish_caustic
        lf = light3[y0:y1, x0:x1].astype(np.float32)
        lf *= fc / 128.0
        lf += 1.0 - fc
        lf *= self.scene.vignetting[y0:y1, x0:x1, None]
        col *= lf
        # the frame's sensor noise on the fish too (it is baked into the background)
        col += noisy[y0:y1, x0:x1]
        col -= self._bg[y0:y1, x0:x1]
        # over the floor with the blurred coverage: roi + a (col - roi)
        roi = frame[y0:y1, x0:x1].astype(np.float32)
        col -= roi
        col *= alpha[..., None]
        roi += col
        np.clip(roi, 0, 255, out=roi)
        frame[y0:y1, x0:x1] = roi.astype(np.uint8)


# --------------------------------------------------------------------------------------
# trials
# --------------------------------------------------------------------------------------


def frame_times(truth_df: pd.DataFrame, fps: float, *, n_frames: int | None = None) -> np.ndarray:
    """Frame timestamps ``t_first + i / fps`` covering the truth's time range."""
    t = np.asarray(truth_df["t"], float)
    n = int(math.floor((t[-1] - t[0]) * fps + 1e-6)) + 1
    if n_frames is not None:
        n = min(n, int(n_frames))
    return t[0] + np.arange(n) / float(fps)


def subframe_poses(
    truth_df: pd.DataFrame, times: np.ndarray, *, exposure: float, n_subframes: int
) -> np.ndarray:
    """Poses (n_frames, n_subframes, 6) over each exposure, linear in time per column.

    Sub-frame instants are the midpoints of ``n_subframes`` equal parts of
    ``[t - exposure/2, t + exposure/2]``.  ``theta0`` is unwrapped first, so a heading
    passing +-pi interpolates the short way.
    """
    missing = [c for c in ("t", *POSE_COLUMNS) if c not in truth_df.columns]
    if missing:
        raise ValueError(f"truth DataFrame lacks column(s) {missing}")
    t = np.asarray(truth_df["t"], float)
    if np.any(np.diff(t) <= 0):
        raise ValueError("truth 't' must be strictly increasing")
    offs = exposure * ((np.arange(n_subframes) + 0.5) / n_subframes - 0.5)
    ts = (np.asarray(times, float)[:, None] + offs[None, :]).ravel()
    cols = []
    for c in POSE_COLUMNS:
        v = np.asarray(truth_df[c], float)
        if c == "theta0":
            v = np.unwrap(v)
        cols.append(np.interp(ts, t, v))
    return np.stack(cols, axis=-1).reshape(len(times), n_subframes, 6)


def render_trial(
    truth_df: pd.DataFrame,
    *,
    look: str,
    camera: PinholeCamera,
    fps: float,
    exposure: float | None = None,
    seed: int = 0,
    n_subframes: int = 4,
    n_frames: int | None = None,
    renderer: Renderer | None = None,
    **renderer_options,
) -> Iterator[np.ndarray]:
    """BGR uint8 frames of a trial, deterministic for a seed.

    Parameters
    ----------
    truth_df
        columns ``t, x0, y0, theta0, phi1, phi2, phi3`` (world frame, SI), at frame times
        or denser (interpolated linearly per column).
    look, camera, fps, seed : keyword-only
        appearance, true camera, frame rate, seed of everything random.
    exposure : keyword-only
        shutter time in s; default half the frame interval.
    n_subframes : keyword-only
        motion-blur sub-samples per exposure.
    n_frames : keyword-only
        cap on the number of frames.
    renderer : keyword-only
        a prebuilt :class:`Renderer` (then look/seed/options are ignored).
    **renderer_options
        further keyword options of :class:`Renderer` (swim_depth_m, noise, shadow, ...).

    Yields
    ------
    numpy.ndarray
        (H, W, 3) uint8 frames; frame i is centred on ``t_first + i / fps``.
    """
    exposure = 0.5 / fps if exposure is None else float(exposure)
    if exposure < 0 or exposure > 1.0 / fps + 1e-12:
        raise ValueError(f"exposure {exposure} s must lie in [0, 1/fps]")
    times = frame_times(truth_df, fps, n_frames=n_frames)
    rnd = renderer or Renderer(
        camera, look=look, seed=seed, n_subframes=n_subframes, **renderer_options
    )
    poses = subframe_poses(truth_df, times, exposure=exposure, n_subframes=rnd.n_subframes)

    def gen() -> Iterator[np.ndarray]:
        for i, t in enumerate(times):
            yield rnd.render(float(t), poses[i], frame_index=i)

    return gen()


# --------------------------------------------------------------------------------------
# consistency of the projection
# --------------------------------------------------------------------------------------


def reprojection_error_px(
    camera: PinholeCamera,
    *,
    swim_depth_m: float = 0.0,
    n_poses: int = 30,
    seed: int = 0,
    body: BodyParams | None = None,
    shape: FishShape | None = None,
    robot: RobotDescription | None = None,
) -> dict[str, float]:
    """How exactly the renderer puts the fish where the camera (and the sidecar) say.

    Two checks:

    * ``mask_*``: for random poses in the tank, the intensity centroid of the rendered
      (noise-free, anti-aliased) head-link mask vs. ``camera.project`` of the head-link
      polygon's world area centroid (at the swim depth);
    * ``calib_*``: the sidecar calibration's :class:`~pipeline.camera.CameraModel` vs. the
      true camera over a grid of the tank (px) and its world round trip (mm).

    Returns
    -------
    dict
        ``mask_max_px``, ``mask_rms_px``, ``calib_max_px``, ``calib_max_mm``.
    """
    rng = np.random.default_rng(seed)
    shape, body = robot_parts(robot, shape, body)
    L, Wd = camera.tank_size_m
    poses = np.c_[
        rng.uniform(0.5, L - 0.5, n_poses),
        rng.uniform(0.5, Wd - 0.5, n_poses),
        rng.uniform(-np.pi, np.pi, n_poses),
        rng.uniform(-0.4, 0.4, (n_poses, 3)),
    ]
    o = fish_outline(*poses.T, shape=shape, body=body)
    errs = []
    for i in range(n_poses):
        head = o["head"][i]
        c_world = polygon_centroid(head)
        pts = np.c_[head, np.full(len(head), -swim_depth_m)]
        uv = camera.project(pts)
        truth = camera.project(np.r_[c_world, -swim_depth_m][None, :])[0]
        r = Renderer._roi([uv], camera.width, camera.height, 3)
        if r is None:
            continue
        x0, y0, x1, y1 = r
        a = Renderer.coverage([[uv]], (x0, y0), (y1 - y0, x1 - x0))
        yy, xx = np.mgrid[y0:y1, x0:x1]
        c = np.array([(a * xx).sum(), (a * yy).sum()]) / a.sum()
        errs.append(np.hypot(*(c - truth)))
    cal = calibration_round_trip_error(camera, swim_depth_m=swim_depth_m)
    e = np.asarray(errs)
    return {
        "mask_max_px": float(e.max()),
        "mask_rms_px": float(np.sqrt(np.mean(e**2))),
        "calib_max_px": cal["max_px"],
        "calib_max_mm": cal["max_mm"],
    }
