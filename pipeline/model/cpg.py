"""Hopf-oscillator central pattern generator, paper eq. (1) and table 1.

Two oscillators drive the active joints J1, J2.  Oscillator i has state
x_i = (zeta_i, psi_i - b_i) and, uncoupled, the Hopf normal form

    zeta_dot = -omega (psi - b) + zeta (A_i - r_i^2)
    psi_dot  =  omega  zeta     + (psi - b)(A_i - r_i^2),   r_i^2 = zeta^2 + (psi-b)^2,

whose stable limit cycle has radius sqrt(A_i) and angular frequency omega; the
joint angle is phi_i = c_i psi_i (degrees, converted to radians here).

Coupling (``ModelConventions.cpg_coupling``):

* ``"phase_locked"`` (default) -- diffusive coupling towards the target cycle
  x_2 = s R(-xi) x_1 with s = sqrt(A2/A1):

      x_2_dot += h1 (s R(-xi) x_1 - x_2),   x_1_dot += h2 (R(xi) x_2 / s - x_1).

  Both terms vanish on the target cycle, so the steady state has exactly the
  amplitudes c sqrt(A_i) (26.2 and 30.3 deg), the rear joint lags by exactly xi and
  the frequency is omega: what DEVELOPERS.md asks the model to be driven with.
* ``"paper"`` -- eq. (1) literally: oscillator 1 receives h2 (zeta_2 sin xi +
  psi_2 cos xi) in its psi equation, oscillator 2 receives h1 (zeta_1 cos xi +
  psi_1 sin xi) in its zeta equation.  Its phase-locked state lags about 6 deg less
  than xi and its amplitudes are ~10 % above c sqrt(A) (see tests/test_cpg.py).

Start from rest (``ModelConventions.cpg_start``): ``"hopf"`` (default) grows the
oscillators from a small seed; ``"ramp"`` starts them on their cycle and scales the joint
commands by a smooth soft-start envelope (:func:`start_envelope`).

The model's omega is 2 pi f with f the *measured* tail-beat frequency; the robot's
CPG setting maps to f through ``ModelConventions.omega_to_frequency_ratio``.

The functions below are numba-compiled so the simulator's inner loop can call them;
they are plain functions of arrays and also callable from Python.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from pipeline.model.params import CPGParams, ModelConventions

COUPLING_CODES = {"phase_locked": 0, "paper": 1}


def cpg_parameter_vector(
    cpg: CPGParams, conventions: ModelConventions, tail_beat_frequency: float, xi_deg: float
) -> np.ndarray:
    """Pack the CPG settings for the compiled kernels.

    Layout: [A1, A2, h1, h2, c, b, omega_model (rad/s), xi (rad), coupling code,
    soft-start ramp length (s; 0 = the Hopf start, see ``ModelConventions.cpg_start``)].
    """
    if not (math.isfinite(tail_beat_frequency) and tail_beat_frequency > 0):
        raise ValueError(f"tail_beat_frequency={tail_beat_frequency} Hz must be > 0")
    if not math.isfinite(xi_deg):
        raise ValueError(f"xi_deg={xi_deg} must be finite")
    return np.array(
        [
            cpg.A1,
            cpg.A2,
            cpg.h1,
            cpg.h2,
            cpg.c,
            cpg.b,
            2.0 * math.pi * tail_beat_frequency,
            math.radians(xi_deg),
            COUPLING_CODES[conventions.cpg_coupling],
            conventions.cpg_ramp_s if conventions.cpg_start == "ramp" else 0.0,
        ]
    )


def cpg_initial_state(cpg: CPGParams, conventions: ModelConventions,
                      xi_deg: float = 0.0) -> np.ndarray:
    """The CPG state at t = 0 for ``conventions.cpg_start``.

    ``"hopf"``: a seed near rest, radius ``cpg_start_fraction * sqrt(A_i)``, both at
    phase 0.  The Hopf growth from this seed is the smooth start from rest (joints start
    at their bias with near-zero velocity and the amplitude grows over a few tenths of a
    second, as the robot's CPG does after switch-on).

    ``"ramp"``: both oscillators on the phase-locked cycle (x1 = (sqrt(A1), 0), x2 =
    s R(-xi) x1, lag ``xi_deg``); the joints' start from rest is then the soft-start
    envelope of :func:`start_envelope`.
    """
    if conventions.cpg_start == "ramp":
        xi = math.radians(xi_deg)
        r2 = math.sqrt(cpg.A2)
        return np.array([math.sqrt(cpg.A1), cpg.b, r2 * math.cos(xi),
                         cpg.b - r2 * math.sin(xi)])
    f = conventions.cpg_start_fraction
    return np.array([f * math.sqrt(cpg.A1), cpg.b, f * math.sqrt(cpg.A2), cpg.b])


@nb.njit(cache=True)
def start_envelope(t, ramp_s, phi, dphi, ddphi):
    """Scale joint commands by the soft-start envelope g(t) = 3s^2 - 2s^3, s = t/ramp_s.

    In place, with the product rule: phi -> g phi, dphi -> g dphi + g' phi,
    ddphi -> g ddphi + 2 g' dphi + g'' phi; g = 1 from ``ramp_s`` on.
    """
    if t >= ramp_s:
        return
    s = max(t, 0.0) / ramp_s
    g = s * s * (3.0 - 2.0 * s)
    g1 = 6.0 * s * (1.0 - s) / ramp_s
    g2 = (6.0 - 12.0 * s) / (ramp_s * ramp_s)
    for i in range(2):
        ddphi[i] = g * ddphi[i] + 2.0 * g1 * dphi[i] + g2 * phi[i]
        dphi[i] = g * dphi[i] + g1 * phi[i]
        phi[i] = g * phi[i]


@nb.njit(cache=True, fastmath=False)
def cpg_rhs(s, prm, out):
    """Time derivative of the CPG state ``s`` = [zeta1, psi1, zeta2, psi2] into ``out``."""
    A1, A2, h1, h2, b, w, xi = prm[0], prm[1], prm[2], prm[3], prm[5], prm[6], prm[7]
    z1, p1, z2, p2 = s[0], s[1] - b, s[2], s[3] - b
    g1 = A1 - z1 * z1 - p1 * p1
    g2 = A2 - z2 * z2 - p2 * p2
    dz1 = -w * p1 + z1 * g1
    dp1 = w * z1 + p1 * g1
    dz2 = -w * p2 + z2 * g2
    dp2 = w * z2 + p2 * g2
    cx, sx = math.cos(xi), math.sin(xi)
    if prm[8] == 0.0:
        sc = math.sqrt(A2 / A1)
        # target of oscillator 2: s R(-xi) x1 ; of oscillator 1: R(xi) x2 / s
        t2z = sc * (cx * z1 + sx * p1)
        t2p = sc * (-sx * z1 + cx * p1)
        t1z = (cx * z2 - sx * p2) / sc
        t1p = (sx * z2 + cx * p2) / sc
        dz1 += h2 * (t1z - z1)
        dp1 += h2 * (t1p - p1)
        dz2 += h1 * (t2z - z2)
        dp2 += h1 * (t2p - p2)
    else:
        dp1 += h2 * (z2 * sx + p2 * cx)
        dz2 += h1 * (z1 * cx + p1 * sx)
    out[0] = dz1
    out[1] = dp1
    out[2] = dz2
    out[3] = dp2


@nb.njit(cache=True)
def cpg_joint_command(s, prm, phi, dphi, ddphi):
    """Joint angles phi1, phi2 (rad) and their first two derivatives from CPG state ``s``.

    psi_ddot is the exact chain-rule derivative d/dt psi_dot(s) = grad(psi_dot) . s_dot;
    the coupling terms are linear so their derivative is the coupling of s_dot.
    """
    sd = np.empty(4)
    cpg_rhs(s, prm, sd)
    A1, A2, h1, h2, c, b, w, xi = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7]
    z1, p1, z2, p2 = s[0], s[1] - b, s[2], s[3] - b
    dz1, dp1, dz2, dp2 = sd[0], sd[1], sd[2], sd[3]
    g1 = A1 - z1 * z1 - p1 * p1
    g2 = A2 - z2 * z2 - p2 * p2
    dg1 = -2.0 * (z1 * dz1 + p1 * dp1)
    dg2 = -2.0 * (z2 * dz2 + p2 * dp2)
    ddp1 = w * dz1 + dp1 * g1 + p1 * dg1
    ddp2 = w * dz2 + dp2 * g2 + p2 * dg2
    cx, sx = math.cos(xi), math.sin(xi)
    if prm[8] == 0.0:
        sc = math.sqrt(A2 / A1)
        ddp1 += h2 * ((sx * dz2 + cx * dp2) / sc - dp1)
        ddp2 += h1 * (sc * (-sx * dz1 + cx * dp1) - dp2)
    else:
        ddp1 += h2 * (dz2 * sx + dp2 * cx)
    k = c * math.pi / 180.0
    phi[0] = k * s[1]
    phi[1] = k * s[3]
    dphi[0] = k * dp1
    dphi[1] = k * dp2
    ddphi[0] = k * ddp1
    ddphi[1] = k * ddp2
