"""Effects the base model lacks, each a model extension (``pipeline.model.extensions`` hooks).

They are physics shared by the virtual tank (``pipeline.synth`` injects them) and the gap
diagnosis (``pipeline.gap`` fits them), registered under the contract's names in
:data:`EFFECTS`.  Every effect has physical parameters and a ``size`` knob that scales
them from a reference value: ``size = 0`` reproduces the base model exactly (each kernel
then adds exactly nothing), ``size = 1`` changes Vx or Vy by roughly 0.01 m/s RMS, a few
times the vision measurement noise floor.

Each class carries its metadata: ``side`` (``"model"``: it changes the dynamics;
``"measurement"``: it changes what the camera sees), ``size_bounds`` and ``size_scan``
(the range a fit may give the size and the coarse start scan), ``min_simulated_size``
(below it a fit interpolates towards size 0), :meth:`Effect.applicable` (when a trial
can test it) and ``description``.  A new effect is one class here, decorated with
:func:`register_effect`, and its kernel's entry in :mod:`pipeline.model.builtin_hooks`
(one tuple entry, one branch), which runs it through the disk-cached integrator; a
kernel without one runs through the composed hooks, compiled anew in every process.

=====================  ==========================================================
name                   physics
=====================  ==========================================================
``servo_lag``          J1, J2 follow the CPG command through a first-order lag tau
``joint_damping``      viscous (c_v) and Coulomb (c_c) friction on the passive J3
``reynolds_drag``      drag coefficients scale as (|v|/v_ref)^(-alpha) (Re dependence)
``reactive_thrust``    Lighthill-type reactive thrust 1/2 C_T rho S_fin w^2 on the fin
``wave_disturbance``   wall-reflected waves: torques on J3 and yaw, stronger near walls
``current_drift``      slow gyre-plus-drift water current; drag on relative velocity
``camera_distortion``  the sidecar's lens model differs from the true camera (k1, k2)
=====================  ==========================================================
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numba as nb
import numpy as np

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.model.extensions import ModelExtension, SimulationContext

# ------------------------------------------------------------------ kernels


@nb.njit(cache=True)
def _servo_lag_drive(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd):
    # first-order servo: tau phi_dot + phi = phi_cmd; es holds the actual angles.
    tau = hp[0]
    for i in range(2):
        if tau <= 0.0:
            phi[i] = phi_c[i]
            dphi[i] = dphi_c[i]
            ddphi[i] = ddphi_c[i]
            esd[i] = dphi_c[i]
        else:
            phi[i] = es[i]
            dphi[i] = (phi_c[i] - es[i]) / tau
            ddphi[i] = (dphi_c[i] - dphi[i]) / tau
            esd[i] = dphi[i]


@nb.njit(cache=True)
def _joint_damping_force(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    # viscous + smoothed Coulomb friction torque on the passive joint (generalized phi3)
    c_v, c_c, eps = hp[0], hp[1], hp[2]
    Q[5] -= c_v * pd[5] + c_c * math.tanh(pd[5] / eps)


@nb.njit(cache=True)
def _drag_increment(i, vxl, vyl, kx, ky, th, J, Q):
    ct = math.cos(th[i])
    st = math.sin(th[i])
    fxl = -kx * abs(vxl) * vxl
    fyl = -ky * abs(vyl) * vyl
    fx = ct * fxl - st * fyl
    fy = st * fxl + ct * fyl
    for c in range(6):
        Q[c] += J[i, 0, c] * fx + J[i, 1, c] * fy


@nb.njit(cache=True)
def _reynolds_force(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    # c(Re) = c * (|v|/v_ref)^(-alpha) - c : the increment over the base drag.
    alpha, v_ref, v_min = hp[0], hp[1], hp[2]
    if alpha == 0.0:
        return
    for i in range(4):
        ct = math.cos(th[i])
        st = math.sin(th[i])
        vxl = ct * v[i, 0] + st * v[i, 1]
        vyl = -st * v[i, 0] + ct * v[i, 1]
        sp = max(math.hypot(v[i, 0], v[i, 1]), v_min)
        g = (sp / v_ref) ** (-alpha) - 1.0
        _drag_increment(i, vxl, vyl, g * hp[3 + i], g * hp[7 + i], th, J, Q)


@nb.njit(cache=True)
def _reactive_force(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    # Lighthill: mean thrust ~ 1/2 m_v w^2 with w the fin's lateral velocity; here
    # F = 1/2 C_T rho S w|w|... squared magnitude, along the fin's forward axis at its CM.
    k = hp[0]
    if k == 0.0:
        return
    ct = math.cos(th[3])
    st = math.sin(th[3])
    w = -st * v[3, 0] + ct * v[3, 1]
    f = k * w * w
    fx = ct * f
    fy = st * f
    for c in range(6):
        Q[c] += J[3, 0, c] * fx + J[3, 1, c] * fy


@nb.njit(cache=True)
def _wave_force(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    # hp: [amp_joint, amp_yaw, L, W, wall_length, n, f_1..f_n, phase_1..phase_n, yph_1..]
    a3, a0, length, width, lw = hp[0], hp[1], hp[2], hp[3], hp[4]
    n = int(hp[5])
    if a3 == 0.0 and a0 == 0.0:
        return
    x = p[0]
    y = p[1]
    d = min(x, length - x, y, width - y)
    gain = 1.0 + 2.0 * math.exp(-max(d, 0.0) / lw)
    s3 = 0.0
    s0 = 0.0
    for k in range(n):
        fk = hp[6 + k]
        s3 += math.sin(2.0 * math.pi * fk * t + hp[6 + n + k])
        s0 += math.sin(2.0 * math.pi * fk * t + hp[6 + 2 * n + k])
    Q[5] += gain * a3 * s3 / math.sqrt(n)
    Q[2] += gain * a0 * s0 / math.sqrt(n)


@nb.njit(cache=True)
def _current_force(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    # water velocity u(x, y) = uniform drift + one gyre filling the tank; drag on the
    # velocity relative to the water, as an increment over the base (still-water) drag.
    ux0, uy0, gyre, length, width = hp[0], hp[1], hp[2], hp[3], hp[4]
    if ux0 == 0.0 and uy0 == 0.0 and gyre == 0.0:
        return
    for i in range(4):
        xi = r[i, 0]
        yi = r[i, 1]
        ux = ux0 + gyre * math.sin(math.pi * xi / length) * math.cos(math.pi * yi / width)
        # divergence-free, no flow through the walls
        uy = uy0 - gyre * (width / length) * math.cos(math.pi * xi / length) * math.sin(
            math.pi * yi / width
        )
        ct = math.cos(th[i])
        st = math.sin(th[i])
        vxl = ct * v[i, 0] + st * v[i, 1]
        vyl = -st * v[i, 0] + ct * v[i, 1]
        uxl = ct * ux + st * uy
        uyl = -st * ux + ct * uy
        # new drag minus base drag
        _drag_increment(i, vxl - uxl, vyl - uyl, hp[5 + i], hp[9 + i], th, J, Q)
        _drag_increment(i, vxl, vyl, -hp[5 + i], -hp[9 + i], th, J, Q)


def _drag_constants(context: SimulationContext) -> tuple[np.ndarray, np.ndarray]:
    c = context.coefficients
    geo = context.body.arrays()
    half_rho = 0.5 * context.fluid_density
    cf = np.array([c["cf0"], c["cf12"], c["cf12"], c["cf3"]])
    cd = np.array([c["cd0"], c["cd12"], c["cd12"], c["cd3"]])
    return half_rho * cf * geo["area_x"], half_rho * cd * geo["area_y"]


# ------------------------------------------------------------------ effects


#: fitted range of an effect's size unless it says otherwise (its reference is size 1)
DEFAULT_SIZE_BOUNDS = (0.0, 24.0)
#: sizes scanned for the start of a size fit unless the effect says otherwise
DEFAULT_SIZE_SCAN = (0.3, 1.0, 2.0, 4.0, 8.0, 16.0)


@dataclass
class Effect(ModelExtension):
    """An unmodelled effect: reference parameters scaled by ``size``, and its metadata."""

    #: parameter values at size 1 (subclasses); size scales the ``scaled`` ones
    reference: ClassVar[dict[str, float]] = {}
    scaled: ClassVar[tuple[str, ...]] = ()
    #: "model" (changes the dynamics) or "measurement" (changes what the camera sees)
    side: ClassVar[str] = "model"
    #: range a fit may give the size
    size_bounds: ClassVar[tuple[float, float]] = DEFAULT_SIZE_BOUNDS
    #: sizes a fit scans for its start (a few Gauss-Newton steps do not reach a large one)
    size_scan: ClassVar[tuple[float, ...]] = DEFAULT_SIZE_SCAN
    #: sizes in (0, this) are not simulated but interpolated from 0 and this (stiff there)
    min_simulated_size: ClassVar[float] = 0.0
    #: one line: what the effect is, physically
    description: ClassVar[str] = ""

    params: dict[str, float] = field(default_factory=dict)
    size: float = 1.0

    def __post_init__(self) -> None:
        unknown = set(self.params) - set(self.reference)
        if unknown:
            raise ValueError(f"{self.name}: unknown parameter(s) {sorted(unknown)}; "
                             f"known: {sorted(self.reference)}")
        if not (math.isfinite(self.size) and self.size >= 0):
            raise ValueError(f"{self.name}: size={self.size} must be >= 0")

    @classmethod
    def applicable(cls, calibration: Mapping[str, Any]) -> str | None:
        """Why a trial with this sidecar calibration cannot test the effect (None: it can)."""
        return None

    @property
    def values(self) -> dict[str, float]:
        """Effective parameters: given values, else reference x size for scaled ones."""
        out = {}
        for k, ref in self.reference.items():
            if k in self.params:
                out[k] = float(self.params[k])
            else:
                out[k] = ref * self.size if k in self.scaled else ref
        return out

    def describe(self) -> dict[str, Any]:
        return {"size": self.size, **self.values}


#: contract name -> effect class, in registration order
EFFECTS: dict[str, type[Effect]] = {}


def register_effect(cls: type[Effect]) -> type[Effect]:
    """Class decorator: register an effect under its ``name`` (the dataclass default)."""
    EFFECTS[cls.__dataclass_fields__["name"].default] = cls
    return cls


@register_effect
@dataclass
class ServoLag(Effect):
    name: str = "servo_lag"
    n_states: int = 2
    reference: ClassVar = {"tau_s": 0.03}
    scaled: ClassVar = ("tau_s",)
    min_simulated_size: ClassVar = 0.2
    description: ClassVar = "J1, J2 follow the CPG command through a first-order lag tau_s"
    drive_kernel = _servo_lag_drive

    def pack(self, context):
        return np.array([self.values["tau_s"]])


@register_effect
@dataclass
class JointDamping(Effect):
    name: str = "joint_damping"
    reference: ClassVar = {"c_viscous": 8e-4, "c_coulomb": 3e-4, "epsilon": 0.05}
    scaled: ClassVar = ("c_viscous", "c_coulomb")
    description: ClassVar = "viscous and Coulomb friction on the passive joint J3"
    force_kernel = _joint_damping_force

    def pack(self, context):
        v = self.values
        return np.array([v["c_viscous"], v["c_coulomb"], v["epsilon"]])


@register_effect
@dataclass
class ReynoldsDrag(Effect):
    name: str = "reynolds_drag"
    reference: ClassVar = {"alpha": 0.06, "v_ref": 0.3, "v_min": 0.02}
    scaled: ClassVar = ("alpha",)
    description: ClassVar = ("drag coefficients scale as (|v| / v_ref)^-alpha (Reynolds-number "
                              "dependence)")
    force_kernel = _reynolds_force

    def pack(self, context):
        v = self.values
        kx, ky = _drag_constants(context)
        return np.concatenate([[v["alpha"], v["v_ref"], v["v_min"]], kx, ky])


@register_effect
@dataclass
class ReactiveThrust(Effect):
    name: str = "reactive_thrust"
    reference: ClassVar = {"c_thrust": 0.03}
    scaled: ClassVar = ("c_thrust",)
    description: ClassVar = "Lighthill-type reactive thrust 1/2 C_T rho S_fin w^2 on the caudal fin"
    force_kernel = _reactive_force

    def pack(self, context):
        area = context.body.links[3].area_y
        return np.array([0.5 * context.fluid_density * area * self.values["c_thrust"]])


@register_effect
@dataclass
class WaveDisturbance(Effect):
    name: str = "wave_disturbance"
    reference: ClassVar = {"torque_joint": 6e-3, "torque_yaw": 9e-3, "wall_length": 0.6,
                           "f_low": 0.4, "f_high": 1.2, "n_waves": 4}
    scaled: ClassVar = ("torque_joint", "torque_yaw")
    description: ClassVar = ("wall-reflected waves: random-phase torques on J3 and the yaw, "
                              "stronger near walls")
    force_kernel = _wave_force
    tank_size: tuple[float, float] = DEFAULT_TANK_SIZE_M

    def pack(self, context):
        v = self.values
        n = int(v["n_waves"])
        rng = np.random.default_rng(context.seed + 7919)
        freqs = rng.uniform(v["f_low"], v["f_high"], n)
        ph = rng.uniform(0, 2 * np.pi, 2 * n)
        return np.concatenate([[v["torque_joint"], v["torque_yaw"], *self.tank_size,
                                v["wall_length"], n], freqs, ph])


@register_effect
@dataclass
class CurrentDrift(Effect):
    name: str = "current_drift"
    reference: ClassVar = {"u_x": 0.0, "u_y": 0.004, "gyre": 0.008}
    scaled: ClassVar = ("u_x", "u_y", "gyre")
    description: ClassVar = ("slow gyre-plus-drift water current: drag acts on the velocity "
                              "relative to it")
    force_kernel = _current_force
    tank_size: tuple[float, float] = DEFAULT_TANK_SIZE_M

    def pack(self, context):
        v = self.values
        kx, ky = _drag_constants(context)
        return np.concatenate([[v["u_x"], v["u_y"], v["gyre"], *self.tank_size], kx, ky])


@register_effect
@dataclass
class CameraDistortion(Effect):
    """Measurement-side: the sidecar's k1, k2 differ from the true lens by delta_k1, k2.

    The virtual tank renders with the true camera and writes the perturbed model into
    the sidecar.  ``observe`` maps a true head track to what the pipeline then measures
    (true pixels mapped back through the wrong calibration), given the two
    :class:`pipeline.camera.CameraModel` objects via ``cameras=(true, assumed)``.
    """

    name: str = "camera_distortion"
    reference: ClassVar = {"delta_k1": 0.04, "delta_k2": -0.01}
    scaled: ClassVar = ("delta_k1", "delta_k2")
    side: ClassVar = "measurement"
    size_bounds: ClassVar = (-24.0, 24.0)
    size_scan: ClassVar = (-4.0, -1.0, 0.5, 2.0, 6.0, 16.0)
    description: ClassVar = "the sidecar's lens distortion (k1, k2) differs from the true camera's"
    cameras: tuple | None = None

    @classmethod
    def applicable(cls, calibration: Mapping[str, Any]) -> str | None:
        """A lens error is testable only where the sidecar gives a lens (camera matrix)."""
        if calibration.get("camera_matrix") is None:
            return "no camera_matrix in the sidecars: lens error untestable"
        return None

    def observe(self, frame):
        if self.cameras is None or self.size == 0:
            return frame
        true_cam, assumed = self.cameras
        out = frame.copy()
        for xc, yc in (("x0", "y0"), ("xt", "yt")):
            if xc in out:
                xy = out[[xc, yc]].to_numpy()
                # the true camera (a PinholeCamera) or any model with world_to_pixel
                project = getattr(true_cam, "project_xy", None) or true_cam.world_to_pixel
                uv = project(xy)
                out[[xc, yc]] = assumed.pixel_to_world(uv)
        return out


def make_effect(name: str, size: float = 1.0, **params: float) -> Effect:
    """An effect by its contract name."""
    try:
        cls = EFFECTS[name]
    except KeyError:
        raise ValueError(f"unknown effect {name!r}; known: {sorted(EFFECTS)}") from None
    return cls(params=params, size=size)
