"""Named views of the numba kernels' positional parameter and result arrays.

The kernels of :mod:`pipeline.vision._kernels` take and return plain float64 arrays
(numba compiles one specialisation for them, and a frame's call costs nothing to set up).
Each array has one named class here that packs it (``pack``) or unpacks it
(``unpack``), so no other code indexes them by position.  The per-frame ones are slotted
dataclasses (cheaper to make than frozen ones: they are made once per frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: length of :func:`~pipeline.vision._kernels.pose_core`'s result array
POSE_RESULT_SIZE = 21


@dataclass(frozen=True)
class ForegroundParams:
    """Parameters of :func:`~pipeline.vision._kernels.foreground` (its ``params`` array).

    Attributes
    ----------
    noise_floor, noise_floor_d : sensor-noise floor per channel and along the contrast
        direction, DN.
    t_any, t_d : foreground thresholds in robust floor sigmas (any channel / along d).
    a_bin : lowest soft alpha of the binary silhouette (0-1).
    shadow_min : lowest brightness ratio a shadow reaches (0-1).
    shadow_spread : relative noise of the shadow model (compression, uneven light).
    glare_tau : brightening of every channel that marks glare, DN.
    glare_on : whether glare is told from the fish by colour.
    den_min : smallest alpha scale ``(fish - floor) . d``, DN.
    veto_dark : the fish brightens some channel, so pixels darker in every channel are
        not fish for the test along d.
    """

    noise_floor: float
    noise_floor_d: float
    t_any: float
    t_d: float
    a_bin: float
    shadow_min: float
    shadow_spread: float
    glare_tau: float
    glare_on: bool
    den_min: float
    veto_dark: bool

    def pack(self) -> np.ndarray:
        """The kernel's (11,) float64 array."""
        return np.array(
            [self.noise_floor, self.noise_floor_d, self.t_any, self.t_d, self.a_bin,
             self.shadow_min, self.shadow_spread, self.glare_tau,
             1.0 if self.glare_on else 0.0, self.den_min, 1.0 if self.veto_dark else 0.0],
            dtype=np.float64,
        )  # fmt: skip

    @classmethod
    def unpack(cls, p: np.ndarray) -> ForegroundParams:
        """Read a packed (11,) array back."""
        return cls(noise_floor=float(p[0]), noise_floor_d=float(p[1]), t_any=float(p[2]),
                   t_d=float(p[3]), a_bin=float(p[4]), shadow_min=float(p[5]),
                   shadow_spread=float(p[6]), glare_tau=float(p[7]), glare_on=bool(p[8] > 0.5),
                   den_min=float(p[9]), veto_dark=bool(p[10] > 0.5))  # fmt: skip


@dataclass(slots=True)
class PoseGeometry:
    """The ``geo`` array of :func:`~pipeline.vision._kernels.pose_core`.

    Attributes
    ----------
    mpp : metres per work pixel.
    head_cut_m : head window = the body in front of this distance behind its centroid.
    head_length_m, mid_length_m, fin_length_m : L0 (nose -> J1), L1 + L2 (J1 -> J3),
        L3 (J3 -> fin tip), m.
    nose_offset_m : head-window centroid -> nose, m (places J1 for the fin-tip search).
    """

    mpp: float
    head_cut_m: float
    head_length_m: float
    mid_length_m: float
    fin_length_m: float
    nose_offset_m: float

    def pack(self) -> np.ndarray:
        """The kernel's (7,) float64 array (the last entry is unused, 0)."""
        return np.array([self.mpp, self.head_cut_m, self.head_length_m, self.mid_length_m,
                         self.fin_length_m, self.nose_offset_m, 0.0])  # fmt: skip


def pack_prior(prior_u: tuple[float, float] | None,
               prior_c: tuple[float, float] | None) -> np.ndarray:  # fmt: skip
    """The ``prior`` array of :func:`~pipeline.vision._kernels.pose_core`:
    ``[use_u, ux, uy, use_c, cx, cy]`` (the window centroid only with an axis)."""
    prior = np.zeros(6)
    if prior_u is not None:
        prior[:3] = (1.0, prior_u[0], prior_u[1])
        if prior_c is not None:
            prior[3:] = (1.0, prior_c[0], prior_c[1])
    return prior


@dataclass(slots=True)
class PoseResult:
    """The ``res`` array :func:`~pipeline.vision._kernels.pose_core` fills.

    Attributes
    ----------
    cx, cy, ux, uy : head-window centroid (world m) and head axis (unit, to the nose).
    tipx, tipy : fin tip, world m (NaN: glare over the fin).
    skew : third moment of the mass along -u (> 0: tail behind).
    mass : silhouette area, m^2.
    n_band, n_band_glare : outline-band pixels of the head window, and those under glare.
    iterations : of the head-window fixed point.
    n_nose : nose samples written to the kernel's nose buffer.
    x_min, x_max, y_min, y_max : silhouette extent, world m.
    tail_glare : glare pixels at the fin.
    fin_area : fin area seen, m^2.
    front_m : front end of the soft mask ahead of the window centroid, m.
    win_area_m2 : head-window area, m^2.
    win_width_m : head window's lateral standard deviation, m.
    """

    cx: float
    cy: float
    ux: float
    uy: float
    tipx: float
    tipy: float
    skew: float
    mass: float
    n_band: int
    n_band_glare: int
    iterations: int
    n_nose: int
    x_min: float
    x_max: float
    y_min: float
    y_max: float
    tail_glare: float
    fin_area: float
    front_m: float
    win_area_m2: float
    win_width_m: float

    @staticmethod
    def buffer() -> np.ndarray:
        """An output array for the kernel."""
        return np.empty(POSE_RESULT_SIZE)

    @classmethod
    def unpack(cls, res: np.ndarray) -> PoseResult:
        """Read the kernel's filled array."""
        f = res[:POSE_RESULT_SIZE].tolist()  # Python floats, as float() of each
        return cls(*f[:8], int(f[8]), int(f[9]), int(f[10]), int(f[11]), *f[12:])
