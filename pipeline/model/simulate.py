"""``simulate``: one straight-swimming trial of the model, fast (numba RK4) or reference.

The model is driven at the trial's *measured* tail-beat frequency f with the CPG
amplitudes and phase lag xi (DEVELOPERS.md): a :class:`TrialSetting` gives
``tail_beat_frequency``, or the robot's ``omega``, converted through
``ModelConventions.omega_to_frequency_ratio``; :class:`SimulationOptions` says how it is
integrated::

    simulate(TrialSetting(joint="JN1", tail_beat_frequency=2.27, xi_deg=70, duration=20))
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numba as nb
import numpy as np
import pandas as pd

from pipeline.model.builtin_hooks import builtin_hook_params
from pipeline.model.cpg import cpg_initial_state, cpg_parameter_vector
from pipeline.model.dynamics import (
    IDX_Q,
    IDX_QD,
    N_BASE,
    N_DIAG,
    N_PHYS,
    drag_point_offsets,
    integrate_rk4,
    rhs_full,
)
from pipeline.model.extensions import (
    ModelExtension,
    PackedExtensions,
    SimulationContext,
    compose_hooks,
    pack_extensions,
)
from pipeline.model.hook_cache import integrate_base, integrate_builtin
from pipeline.model.kinematics import cm_offsets, joint_positions
from pipeline.model.params import HYDRO_NAMES, BodyParams, FishParams
from pipeline.options import OptionGroup

#: head speed (m/s) above which a simulation is declared diverged
DIVERGENCE_SPEED = 20.0


def pack_physics(
    params: FishParams,
    coefficients: dict[str, float],
    stiffness: float | None,
    *,
    fluid: bool = True,
) -> np.ndarray:
    """Physical-parameter vector for the kernels (layout in :mod:`.dynamics`).

    ``fluid=False`` switches the fluid off entirely (no added mass, no drag): the
    vacuum used by the conservation tests.
    """
    geo = params.body.arrays()
    conv = params.conventions
    phys = np.zeros(N_PHYS)
    cma, cia = (coefficients["cma"], coefficients["cIa"]) if fluid else (0.0, 0.0)
    mult = 2.0 if conv.added_mass == "double" else 1.0
    if conv.added_mass_split == "by_area":  # the total cma sum m_i, shared by S_y,i
        share = geo["mass"].sum() * geo["area_y"] / geo["area_y"].sum()
        phys[0:4] = geo["mass"] + mult * cma * share
    else:
        phys[0:4] = geo["mass"] * (1.0 + mult * cma)
    phys[4:8] = params.body.cm_inertia(conv.inertia_about) * (1.0 + mult * cia)
    phys[8:24] = cm_offsets(params.body).ravel()
    if fluid:
        cf = np.array([coefficients[k] for k in ("cf0", "cf12", "cf12", "cf3")])
        cd = np.array([coefficients[k] for k in ("cd0", "cd12", "cd12", "cd3")])
        half_rho = 0.5 * conv.fluid_density
        phys[24:28] = half_rho * cf * geo["area_x"]
        phys[28:32] = half_rho * cd * geo["area_y"]
    phys[32] = 0.0 if stiffness is None else stiffness
    phys[33] = 1.0 if stiffness is None else 0.0
    if conv.drag_point != "cm":
        phys[34:50] = drag_point_offsets(params.body, conv.drag_point).ravel()
        phys[50] = 1.0
    return phys


@nb.njit(cache=False)  # takes hook dispatchers: numba cannot cache those
def _diagnostics(t, Y, phys, cpg_prm, hp, drive_hook, force_hook):
    n = Y.shape[0]
    D = np.full((n, N_DIAG), np.nan)
    dy = np.empty(Y.shape[1])
    diag = np.empty(N_DIAG)
    for i in range(n):
        if np.isfinite(Y[i, 0]):
            rhs_full(t[i], Y[i], phys, cpg_prm, hp, drive_hook, force_hook, dy, diag)
            D[i] = diag
    return D


@dataclass
class SimulationResult:
    """Time series of one simulated trial (SI units, radians, world frame).

    Attributes
    ----------
    t : (N,) time, s
    q, q_dot : (N, 4) generalized coordinates [x0, y0, theta0, phi3] and rates
    phi, phi_dot : (N, 3) joint angles phi1..phi3 and rates
    torque : (N, 2) servo torques tau1, tau2 (N m)
    actuator_power, drag_power : (N,) tau . phi_dot and drag dissipation (W)
    tail_beat_frequency, xi_deg : drive settings
    diverged : True when the integration stopped early (state non-finite / runaway)
    """

    t: np.ndarray
    q: np.ndarray
    q_dot: np.ndarray
    phi: np.ndarray
    phi_dot: np.ndarray
    torque: np.ndarray
    actuator_power: np.ndarray
    drag_power: np.ndarray
    extension_state: np.ndarray
    tail_beat_frequency: float
    xi_deg: float
    stiffness: float | None
    diverged: bool = False
    settings: dict[str, Any] = field(default_factory=dict)
    body: BodyParams | None = None  # the simulated links (None: table 3)

    @property
    def x0(self) -> np.ndarray:
        return self.q[:, 0]

    @property
    def y0(self) -> np.ndarray:
        return self.q[:, 1]

    @property
    def theta0(self) -> np.ndarray:
        return self.q[:, 2]

    @property
    def vx(self) -> np.ndarray:
        """Head-CM velocity along world x (the paper's Vx)."""
        return self.q_dot[:, 0]

    @property
    def vy(self) -> np.ndarray:
        return self.q_dot[:, 1]

    @property
    def speed(self) -> np.ndarray:
        return np.hypot(self.vx, self.vy)

    def whole_cycles(self, n_cycles: int = 5) -> np.ndarray:
        """Boolean mask of the last ``n_cycles`` whole tail-beat periods."""
        period = 1.0 / self.tail_beat_frequency
        t_end = self.t[-1]
        t_start = t_end - n_cycles * period
        if t_start < self.t[0]:
            raise ValueError("simulation shorter than the requested number of cycles")
        return self.t >= t_start - 1e-9

    def steady_speed(self, n_cycles: int = 5) -> float:
        """Mean forward speed over the last whole cycles (net displacement / time).

        Displacement along the mean heading, divided by the span, so the oscillating
        lateral motion does not inflate it.
        """
        m = self.whole_cycles(n_cycles)
        t, x, y = self.t[m], self.x0[m], self.y0[m]
        return float(math.hypot(x[-1] - x[0], y[-1] - y[0]) / (t[-1] - t[0]))

    def mean_abs_power(self, n_cycles: int = 5) -> float:
        """W_T of eq. (19): mean over whole cycles of sum_i |tau_i phi_i_dot|."""
        m = self.whole_cycles(n_cycles)
        p = np.abs(self.torque[m, 0] * self.phi_dot[m, 0]) + np.abs(
            self.torque[m, 1] * self.phi_dot[m, 1]
        )
        return float(np.trapezoid(p, self.t[m]) / (self.t[m][-1] - self.t[m][0]))

    def efficiency(self, n_cycles: int = 5) -> float:
        """Energy efficiency eta = V_steady / W_T, eq. (19), in m/J."""
        return self.steady_speed(n_cycles) / self.mean_abs_power(n_cycles)

    def to_pandas(self) -> pd.DataFrame:
        """Columns named as the contract's truth file, plus torques and powers."""
        return pd.DataFrame(
            {
                "t": self.t,
                "x0": self.x0,
                "y0": self.y0,
                "theta0": self.theta0,
                "phi1": self.phi[:, 0],
                "phi2": self.phi[:, 1],
                "phi3": self.phi[:, 2],
                "vx": self.vx,
                "vy": self.vy,
                "omega0": self.q_dot[:, 2],
                "dphi1": self.phi_dot[:, 0],
                "dphi2": self.phi_dot[:, 1],
                "dphi3": self.phi_dot[:, 2],
                "f_tail": np.full(self.t.shape, self.tail_beat_frequency),
                "tau1": self.torque[:, 0],
                "tau2": self.torque[:, 1],
                "actuator_power": self.actuator_power,
                "drag_power": self.drag_power,
            }
        )

    def link_points(self) -> dict[str, np.ndarray]:
        """Nose, joints, CMs and fin tip over time (see :func:`joint_positions`)."""
        return joint_positions(
            self.x0, self.y0, self.theta0, self.phi[:, 0], self.phi[:, 1], self.phi[:, 2],
            body=self.body,
        )

    def plot(self, *, ax=None, title: str | None = None):
        """Vx, Vy, joint angles and servo power against time; returns the figure."""
        import matplotlib.pyplot as plt

        if ax is None:
            fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
        else:
            fig = ax[0].figure
        ax[0].plot(self.t, self.vx, label="$V_x$")
        ax[0].plot(self.t, self.vy, label="$V_y$")
        ax[0].set_ylabel("head-CM velocity (m/s)")
        ax[0].legend(loc="upper left")
        for i, lab in enumerate(("$\\phi_1$", "$\\phi_2$", "$\\phi_3$")):
            ax[1].plot(self.t, np.degrees(self.phi[:, i]), label=lab)
        ax[1].set_ylabel("joint angle (deg)")
        ax[1].legend(loc="upper left", ncol=3)
        ax[2].plot(self.t, self.actuator_power, label="servo power")
        ax[2].plot(self.t, self.drag_power, label="drag dissipation")
        ax[2].set_ylabel("power (W)")
        ax[2].set_xlabel("time (s)")
        ax[2].legend(loc="upper left")
        ks = "rigid" if self.stiffness is None else f"K={self.stiffness:.3g} N m/rad"
        ax[0].set_title(
            title or f"f = {self.tail_beat_frequency:.2f} Hz, xi = {self.xi_deg:g} deg, {ks}"
        )
        return fig


def _default_substeps(params: FishParams, stiffness: float | None, f: float, dt: float) -> int:
    """RK4 steps per output sample of ``dt`` s (docs/decisions/model-rk4-step.md).

    The step is at most 1/180 s and 1/80 of a tail-beat period, and resolves the passive
    joint's natural period (fin inertia about J3 against the springs) by 40 steps.
    """
    h = min(1.0 / 180.0, 0.0125 / f)
    if stiffness:
        link3 = params.body.links[3]
        inertia = link3.inertia + link3.mass * link3.lc**2
        h = min(h, 2.0 * math.pi * math.sqrt(inertia / stiffness) / 40.0)
    return max(1, math.ceil(dt / h - 1e-9))


@dataclass(frozen=True)
class TrialSetting:
    """One trial of the robot: its build, drive, start and length.

    Attributes
    ----------
    tail_beat_frequency : float, optional
        measured tail-beat frequency the model is driven at, Hz.
    omega : float, optional
        the robot's CPG omega instead (converted by
        ``ModelConventions.omega_to_frequency_ratio``); give exactly one of the two.
    joint : str or None
        passive-joint build ("JN1" .. "JN4"), whose table-2 Ks is used unless
        ``ks_gmm_per_deg`` is given.
    ks_gmm_per_deg : float, None or "from_joint"
        one spring's Ks, g mm/deg (``None``: rigid).
    xi_deg : float
        CPG phase lag of the rear joint, degrees.
    duration, dt : float
        length and output sampling, s (both > 0).
    initial_pose, initial_velocity : sequence of 3 floats
        (x0, y0, theta0) in m, m, rad and their rates at t = 0.
    initial_phi3 : float
        passive-joint angle at t = 0, rad (physics tests).
    cpg_state0 : sequence of 4 floats, optional
        initial CPG state [zeta1, psi1, zeta2, psi2] (default: the small seed of
        :func:`~pipeline.model.cpg.cpg_initial_state`); its negative mirrors the gait.
    seed : int
        seed of the random effects (e.g. a wave disturbance).
    """

    tail_beat_frequency: float | None = None
    omega: float | None = None
    joint: str | None = "JN1"
    ks_gmm_per_deg: float | None | Literal["from_joint"] = "from_joint"
    xi_deg: float = 70.0
    duration: float = 20.0
    dt: float = 1.0 / 30.0
    initial_pose: Sequence[float] = (0.0, 0.0, 0.0)
    initial_velocity: Sequence[float] = (0.0, 0.0, 0.0)
    initial_phi3: float = 0.0
    cpg_state0: Sequence[float] | None = None
    seed: int = 0


class SimulationOptions(OptionGroup):
    """How a trial is integrated, and the physics-test switches.

    Attributes
    ----------
    method : "fast" or "reference"
        numba RK4, or numpy + solve_ivp RK45 at ``rtol``.
    substeps : int, optional
        RK4 steps per output sample (default: from the step limits of
        :func:`_default_substeps`).
    rtol : float
        relative tolerance of the reference integrator.
    check_bounds : bool
        check the hydrodynamic coefficients against their table-4 bounds.
    fluid : bool
        False: vacuum (no added mass, no drag), for the conservation tests.
    actuated : bool
        False: joints frozen at the CPG bias (no motion from the CPG).
    hooks : "auto" or "generic"
        ``"auto"``: the base model and the built-in effects run through the
        disk-cached integrator (:mod:`pipeline.model.hook_cache`), other kernels
        through the composed hooks; ``"generic"``: always the composed hooks (compiled
        in every process; the same numbers).
    """

    method: Literal["fast", "reference"] = "fast"
    substeps: int | None = None
    rtol: float = 1e-9
    check_bounds: bool = True
    fluid: bool = True
    actuated: bool = True
    hooks: Literal["auto", "generic"] = "auto"


#: The default integration (fast RK4, bounds checked, fluid on, actuated).
DEFAULT_OPTIONS = SimulationOptions()


def _drive_frequency(params: FishParams, setting: TrialSetting) -> float:
    """The tail-beat frequency (Hz) the setting drives the model at."""
    if (setting.tail_beat_frequency is None) == (setting.omega is None):
        raise ValueError("give exactly one of tail_beat_frequency (Hz) or omega")
    if setting.tail_beat_frequency is not None:
        return float(setting.tail_beat_frequency)
    return params.tail_beat_frequency(setting.omega)


def _spring(params: FishParams, setting: TrialSetting) -> tuple[float | None, float | None]:
    """(Ks in g mm/deg, spring stiffness in N m/rad) of the setting; None = rigid."""
    ks_gmm_per_deg = setting.ks_gmm_per_deg
    if ks_gmm_per_deg == "from_joint":
        if setting.joint is None:
            raise ValueError("give joint or ks_gmm_per_deg")
        ks_gmm_per_deg = params.joint(setting.joint).ks_gmm_per_deg
    return ks_gmm_per_deg, params.spring_stiffness(ks_gmm_per_deg)


def _checked_coefficients(params: FishParams, coefficients: dict[str, float] | None,
                          check_bounds: bool) -> dict[str, float]:  # fmt: skip
    """The 8 hydrodynamic coefficients (default: table 4's identified values)."""
    coefs = dict(params.hydro.values("identified") if coefficients is None else coefficients)
    if check_bounds:
        return params.hydro.check(coefs)
    unknown = set(coefs) - set(HYDRO_NAMES)
    if unknown:
        raise ValueError(f"unknown hydrodynamic coefficient(s) {sorted(unknown)}")
    return coefs


def _initial_state(params: FishParams, setting: TrialSetting, options: SimulationOptions,
                   stiffness: float | None, es0: np.ndarray) -> np.ndarray:  # fmt: skip
    """State vector at t = 0 (layout in :mod:`.dynamics`)."""
    y0 = np.zeros(N_BASE + es0.size)
    if setting.cpg_state0 is not None:
        y0[0:4] = setting.cpg_state0
    elif options.actuated:
        y0[0:4] = cpg_initial_state(params.cpg, params.conventions, setting.xi_deg)
    else:
        y0[0:4] = [0.0, params.cpg.b, 0.0, params.cpg.b]
    y0[IDX_Q : IDX_Q + 3] = setting.initial_pose
    y0[IDX_Q + 3] = 0.0 if stiffness is None else setting.initial_phi3
    y0[IDX_QD : IDX_QD + 3] = setting.initial_velocity
    y0[N_BASE:] = es0
    return y0


def _fast_integrator(extensions: Sequence[ModelExtension], context: SimulationContext,
                     packed: PackedExtensions, options: SimulationOptions) -> tuple[Any, tuple]:
    """The RK4 integrator for these extensions and the arguments it takes for the hooks.

    The base model and the built-in effects take the disk-cached integrators of
    :mod:`pipeline.model.hook_cache` (hook arguments: the parameters), other kernels (or
    ``options.hooks == "generic"``) ``integrate_rk4`` on the hooks :func:`compose_hooks`
    chains, compiled in this process (parameters, drive hook, force hook).
    """
    builtin_hp = builtin_hook_params(packed) if options.hooks == "auto" else None
    if builtin_hp is None:
        drive, force, hp, _ = compose_hooks(extensions, context)
        return integrate_rk4, (hp, drive, force)
    if all(k is None for k in packed.drive_kernels + packed.force_kernels):
        return integrate_base, (packed.hook_params if packed.hook_params.size else np.zeros(1),)
    return integrate_builtin, (builtin_hp,)


def simulate(
    setting: TrialSetting,
    params: FishParams | None = None,
    *,
    coefficients: dict[str, float] | None = None,
    extensions: Sequence[ModelExtension] = (),
    options: SimulationOptions = DEFAULT_OPTIONS,
) -> SimulationResult:
    """Simulate one trial from rest.

    Parameters
    ----------
    setting
        the trial: build, drive frequency, phase lag, start pose, length, sampling.
    params
        parameter set (table 1-4 defaults).
    coefficients
        the 8 hydrodynamic coefficients (default: table-4 identified values), checked
        against their bounds unless ``options.check_bounds`` is False.
    extensions
        :class:`~pipeline.model.extensions.ModelExtension` objects (unmodelled effects).
    options
        integrator and physics-test switches (:class:`SimulationOptions`).
    """
    params = params or FishParams()
    f = _drive_frequency(params, setting)
    ks_gmm_per_deg, stiffness = _spring(params, setting)
    coefs = _checked_coefficients(params, coefficients, options.check_bounds)
    xi_deg, duration, dt = setting.xi_deg, setting.duration, setting.dt
    context = SimulationContext(
        coefficients=coefs,
        tail_beat_frequency=f,
        xi_deg=xi_deg,
        stiffness=stiffness,
        fluid_density=params.conventions.fluid_density,
        body=params.body,
        seed=setting.seed,
    )
    for ext in extensions:
        coefs = ext.modify_coefficients(coefs)
    context.coefficients = coefs
    if not (duration > 0 and dt > 0):
        raise ValueError(f"duration={duration} and dt={dt} must be > 0")
    phys = pack_physics(params, coefs, stiffness, fluid=options.fluid)
    cpg_prm = cpg_parameter_vector(params.cpg, params.conventions, f, xi_deg)
    if not options.actuated:
        cpg_prm[[0, 1, 6]] = 1e-12, 1e-12, 0.0  # oscillators collapse: phi = bias, no motion
    packed = pack_extensions(extensions, context)
    y0 = _initial_state(params, setting, options, stiffness, packed.initial_state)
    n_out = int(math.floor(duration / dt + 1e-9)) + 1
    t = np.arange(n_out) * dt
    diverged = False
    method = options.method
    if method == "fast":
        sub = options.substeps or _default_substeps(params, stiffness, f, dt)
        integrate, hooks = _fast_integrator(extensions, context, packed, options)
        Y, D, n_done = integrate(y0, 0.0, dt, n_out, sub, phys, cpg_prm, *hooks,
                                 DIVERGENCE_SPEED)
        if n_done < n_out:
            diverged = True
            Y, D, t = Y[:n_done], D[:n_done], t[:n_done]
    elif method == "reference":
        from pipeline.model.reference import integrate_reference

        drive, force, hp, _ = compose_hooks(extensions, context)
        Y = integrate_reference(y0, t, phys, cpg_prm, hp, drive, force, rtol=options.rtol)
        D = _diagnostics(t, Y, phys, cpg_prm, hp, drive, force)
        sub = None
    else:
        raise ValueError(f"method={method!r}: use 'fast' or 'reference'")
    q = Y[:, IDX_Q : IDX_Q + 4].copy()
    qd = Y[:, IDX_QD : IDX_QD + 4].copy()
    if stiffness is None:
        q[:, 3] = 0.0
        qd[:, 3] = 0.0
    return SimulationResult(
        t=t,
        q=q,
        q_dot=qd,
        phi=D[:, 4:7].copy(),
        phi_dot=D[:, 7:10].copy(),
        torque=D[:, 0:2].copy(),
        actuator_power=D[:, 2].copy(),
        drag_power=D[:, 3].copy(),
        extension_state=Y[:, N_BASE:].copy(),
        tail_beat_frequency=f,
        xi_deg=float(xi_deg),
        stiffness=stiffness,
        diverged=diverged,
        body=params.body,
        settings={
            "joint": setting.joint,
            "ks_gmm_per_deg": ks_gmm_per_deg,
            "coefficients": coefs,
            "method": method,
            "substeps": sub,
            "dt": dt,
            "extensions": [e.describe() for e in extensions],
        },
    )
