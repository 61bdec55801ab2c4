"""Typed, validated parameter set of the compliant robotic fish (Chen et al. 2021).

Sources
-------
* table 1 -- Hopf CPG: A1, A2, h1, h2, c, b;
* table 2 -- passive-joint builds JN1..JN4, one torsion spring's constant Ks in g*mm/deg
  (JN4 rigid);
* table 3 -- per-link mass, length, CM position, characteristic areas Sx/Sy, inertia;
* table 4 -- the 8 hydrodynamic coefficients with lower/upper bound, initial and
  identified value.

Everything is SI and radians inside; g*mm/deg and degrees only at the interfaces that
use them (sidecars, tables).  The modelling choices the paper leaves open live in
:class:`ModelConventions`, each a named value with a documented default.

Invalid values (negative mass, Ks < 0, a coefficient outside its bounds, an unknown
key) raise :class:`ValueError` naming the parameter (pydantic's ``ValidationError`` is a
``ValueError``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: 1 g*mm/deg expressed in N*m/rad: 1 gf*mm = 9.80665e-3 N * 1e-3 m, per degree.
GMM_PER_DEG_TO_NM_PER_RAD = 9.80665e-6 * 180.0 / math.pi  # = 5.62e-4

HYDRO_NAMES = ("cma", "cIa", "cf0", "cf12", "cf3", "cd0", "cd12", "cd3")
LINK_NAMES = ("L0", "L1", "L2", "L3")
JOINT_NAMES = ("JN1", "JN2", "JN3", "JN4")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class LinkParams(_Strict):
    """One rigid link (paper table 3), SI units.

    ``lc`` is the distance from the link's front joint J_i to its centre of mass
    (for L0 from the nose J0); ``inertia`` is the moment of inertia about the CM.
    """

    mass: float = Field(gt=0, description="m_i, kg")
    length: float = Field(gt=0, description="l_i, m")
    lc: float = Field(ge=0, description="l_c,i, m (front joint to CM)")
    area_x: float = Field(gt=0, description="S_x,i, m^2 (surface area, axial friction)")
    area_y: float = Field(gt=0, description="S_y,i, m^2 (transversal area, lateral drag)")
    inertia: float = Field(gt=0, description="I_r,i, kg m^2 about the CM")

    @model_validator(mode="after")
    def _cm_on_link(self) -> LinkParams:
        if self.lc > self.length:
            raise ValueError(f"lc={self.lc} must not exceed length={self.length}")
        return self


def _table3() -> tuple[LinkParams, ...]:
    m = (1.40, 0.15, 0.08, 0.10)
    l_ = (0.35, 0.06, 0.03, 0.11)
    lc = (0.19, 0.03, 0.016, 0.03)
    sx = (722e-4, 127e-4, 65e-4, 139e-4)
    sy = (215e-4, 42e-4, 22e-4, 58e-4)
    ir = (609e-4, 2.47e-4, 0.54e-4, 1.28e-4)
    return tuple(
        LinkParams(mass=m[i], length=l_[i], lc=lc[i], area_x=sx[i], area_y=sy[i], inertia=ir[i])
        for i in range(4)
    )


class BodyParams(_Strict):
    """The four links L0 (head), L1, L2 (servo-driven), L3 (caudal fin), table 3."""

    links: tuple[LinkParams, LinkParams, LinkParams, LinkParams] = Field(default_factory=_table3)

    @property
    def body_length(self) -> float:
        """Nose to fin tip, m (0.55 m for table 3; BL in the paper's BL/s)."""
        return float(sum(link.length for link in self.links))

    def cm_inertia(self, about: str = "cm") -> np.ndarray:
        """Inertia of each link about its CM (kg m^2) under ``inertia_about``."""
        geo = self.arrays()
        if about == "cm":
            return geo["inertia"]
        cm = geo["inertia"] - geo["mass"] * geo["lc"] ** 2
        if np.any(cm <= 0):
            raise ValueError("inertia_about='joint' gives a non-positive CM inertia")
        return cm

    def arrays(self) -> dict[str, np.ndarray]:
        """Per-link arrays (mass, length, lc, area_x, area_y, inertia), shape (4,)."""
        keys = ("mass", "length", "lc", "area_x", "area_y", "inertia")
        return {k: np.array([getattr(li, k) for li in self.links], dtype=float) for k in keys}


class CPGParams(_Strict):
    """Hopf-oscillator CPG, eq. (1) and table 1 (A, c and phi in degrees as in the paper).

    ``phi_i = c_i psi_i`` is in degrees; the model converts to radians.
    """

    A1: float = Field(19.08, gt=0)
    A2: float = Field(25.50, gt=0)
    h1: float = Field(4.0, ge=0)
    h2: float = Field(5.0, ge=0)
    c: float = Field(6.0, gt=0)
    b: float = Field(0.0)

    @property
    def amplitudes_deg(self) -> tuple[float, float]:
        """Steady joint amplitudes c*sqrt(A_i): (26.2, 30.3) deg for table 1."""
        return (self.c * math.sqrt(self.A1), self.c * math.sqrt(self.A2))


class HydroCoefficient(_Strict):
    """One table-4 coefficient: bounds, initial value and the paper's identified value."""

    lower: float
    upper: float
    initial: float
    identified: float

    @model_validator(mode="after")
    def _ordered(self) -> HydroCoefficient:
        if not self.lower < self.upper:
            raise ValueError(f"lower={self.lower} must be < upper={self.upper}")
        for name in ("initial", "identified"):
            v = getattr(self, name)
            if not self.lower <= v <= self.upper:
                raise ValueError(f"{name}={v} outside bounds [{self.lower}, {self.upper}]")
        return self


def _table4() -> dict[str, HydroCoefficient]:
    rows = {
        #        lower  upper initial identified
        "cma": (0.01, 1.0, 0.1, 0.06),
        "cIa": (0.1, 3.0, 0.12, 0.1),
        "cf0": (0.01, 1.0, 0.01, 0.01),
        "cf12": (0.01, 1.0, 0.2, 0.01),
        "cf3": (0.01, 1.0, 0.2, 0.01),
        "cd0": (0.01, 6.0, 0.2, 5.69),
        "cd12": (0.01, 6.0, 0.4, 0.014),
        "cd3": (0.1, 15.0, 10.0, 1.66),
    }
    return {
        k: HydroCoefficient(lower=a, upper=b, initial=c, identified=d)
        for k, (a, b, c, d) in rows.items()
    }


class HydroTable(_Strict):
    """Table 4: the 8 hydrodynamic coefficients with bounds."""

    coefficients: dict[str, HydroCoefficient] = Field(default_factory=_table4)

    @field_validator("coefficients")
    @classmethod
    def _names(cls, v: dict[str, HydroCoefficient]) -> dict[str, HydroCoefficient]:
        unknown = set(v) - set(HYDRO_NAMES)
        missing = set(HYDRO_NAMES) - set(v)
        if unknown:
            raise ValueError(f"unknown hydrodynamic coefficient(s) {sorted(unknown)}")
        if missing:
            raise ValueError(f"missing hydrodynamic coefficient(s) {sorted(missing)}")
        return v

    def values(self, which: Literal["identified", "initial"] = "identified") -> dict[str, float]:
        """Coefficient values by name."""
        return {k: getattr(self.coefficients[k], which) for k in HYDRO_NAMES}

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) arrays in :data:`HYDRO_NAMES` order."""
        lo = np.array([self.coefficients[k].lower for k in HYDRO_NAMES])
        hi = np.array([self.coefficients[k].upper for k in HYDRO_NAMES])
        return lo, hi

    def check(self, values: dict[str, float]) -> dict[str, float]:
        """Validate a coefficient set against names and bounds; returns a full copy.

        Raises
        ------
        ValueError
            naming the coefficient that is unknown, missing, not finite or out of bounds.
        """
        unknown = set(values) - set(HYDRO_NAMES)
        if unknown:
            raise ValueError(f"unknown hydrodynamic coefficient(s) {sorted(unknown)}")
        out = {}
        for k in HYDRO_NAMES:
            if k not in values:
                raise ValueError(f"hydrodynamic coefficient {k} missing")
            v = float(values[k])
            c = self.coefficients[k]
            if not math.isfinite(v) or not c.lower <= v <= c.upper:
                raise ValueError(
                    f"hydrodynamic coefficient {k}={v} outside its bounds [{c.lower}, {c.upper}]"
                )
            out[k] = v
        return out


class JointBuild(_Strict):
    """A passive-joint build (table 2): one torsion spring's constant in g*mm/deg, or rigid."""

    name: str
    ks_gmm_per_deg: float | None = Field(description="one spring; None = rigid (JN4)")

    @field_validator("ks_gmm_per_deg")
    @classmethod
    def _non_negative(cls, v: float | None) -> float | None:
        if v is not None and (not math.isfinite(v) or v < 0):
            raise ValueError(f"Ks={v} g*mm/deg must be >= 0 (or null for rigid)")
        return v

    @property
    def rigid(self) -> bool:
        return self.ks_gmm_per_deg is None


def joint_build(joints: dict[str, JointBuild], name: str) -> JointBuild:
    """The build ``name`` of ``joints``; ValueError naming the known ones."""
    try:
        return joints[name]
    except KeyError:
        raise ValueError(f"unknown joint build {name!r}; known: {sorted(joints)}") from None


def _table2() -> dict[str, JointBuild]:
    return {
        "JN1": JointBuild(name="JN1", ks_gmm_per_deg=100.0),
        "JN2": JointBuild(name="JN2", ks_gmm_per_deg=200.0),
        "JN3": JointBuild(name="JN3", ks_gmm_per_deg=300.0),
        "JN4": JointBuild(name="JN4", ks_gmm_per_deg=None),
    }


class ModelConventions(_Strict):
    """Choices the paper leaves open, each named, with its documented default.

    Attributes
    ----------
    omega_to_frequency_ratio
        measured tail-beat frequency f = ratio * omega (robot's CPG setting);
        default 1/(4 pi): omega = 28 -> 2.23 Hz (paper: 2.27 Hz measured).
    springs_per_joint
        number of identical torsion springs on J3; restoring torque
        ``springs_per_joint * Ks * phi3`` and energy ``springs_per_joint/2 Ks phi3^2``
        (eq. 10: E = Ks phi3^2 for the paper's two springs).
    ks_unit_nm_per_rad
        1 g*mm/deg in N*m/rad (5.62e-4).
    added_mass
        ``"morison"``: added mass/inertia enter once, as the Morison reaction
        -m_a a_CM, -I_a theta_ddot (eq. 13), not also in the kinetic energy (eq. 9);
        ``"double"`` reproduces the paper's literal double counting, for comparison.
    cpg_coupling
        ``"phase_locked"`` (default): eq. (1)'s oscillators with a diffusive coupling that
        vanishes on the target cycle, so the steady amplitudes are exactly c sqrt(A_i)
        and the rear joint lags by exactly xi; ``"paper"``: eq. (1) literally (its
        asymmetric coupling gives a lag about 6 deg short of xi, amplitudes ~10 % high).
    cpg_start_fraction
        initial oscillator radius as a fraction of sqrt(A): the smooth start from rest
        is the Hopf growth from this small seed.
    fluid_density
        rho, kg/m^3 (fresh water).
    inertia_about
        ``"cm"``: table 3's I_r is each link's inertia about its own CM (default);
        ``"joint"``: I_r is about the link's front joint J_i (nose for L0), the CM
        inertia then being I_r - m_i lc_i^2 (positive for all four links of table 3,
        so the table is consistent with either reading).
    cpg_start
        how the joints start from rest: ``"hopf"`` (default) -- the oscillators grow
        from the small seed of ``cpg_start_fraction`` (their own Hopf transient, a few
        tenths of a second); ``"ramp"`` -- the oscillators start on their target cycle
        and the joint commands are scaled by a smooth envelope 3s^2 - 2s^3,
        s = t / ``cpg_ramp_s`` (a servo controller's soft start: joints at rest with zero
        velocity at t = 0, full amplitude after ``cpg_ramp_s``).
    cpg_ramp_s
        length of the ``"ramp"`` start, s (unused by ``"hopf"``).
    drag_point
        where along each link the drag of eq. (14) is evaluated and acts: ``"cm"``
        (default, the link's centre of mass, as eq. 14 writes it) or ``"midpoint"``
        (the link's geometric centre, l_i / 2 behind its front joint -- the centre of a
        uniform strip; 2.5 cm further back than the CM on the fin L3).
    added_mass_split
        how the added mass is shared between links: ``"per_link"`` (default,
        m_a,i = cma m_i, eq. 13) or ``"by_area"`` (the same total cma sum m_i, shared in
        proportion to each link's lateral area S_y,i, as strip theory would: the fin
        then carries about three times its ``per_link`` share).  Added inertia stays
        cIa I_i in both.
    """

    omega_to_frequency_ratio: float = Field(1.0 / (4.0 * math.pi), gt=0)
    springs_per_joint: int = Field(2, ge=1)
    ks_unit_nm_per_rad: float = Field(GMM_PER_DEG_TO_NM_PER_RAD, gt=0)
    added_mass: Literal["morison", "double"] = "morison"
    cpg_coupling: Literal["phase_locked", "paper"] = "phase_locked"
    cpg_start_fraction: float = Field(0.02, gt=0, le=1)
    fluid_density: float = Field(1000.0, gt=0)
    inertia_about: Literal["cm", "joint"] = "cm"
    cpg_start: Literal["hopf", "ramp"] = "hopf"
    cpg_ramp_s: float = Field(1.0, gt=0)
    drag_point: Literal["cm", "midpoint"] = "cm"
    added_mass_split: Literal["per_link", "by_area"] = "per_link"


class FishParams(_Strict):
    """The complete, validated parameter set; load/save as JSON or YAML."""

    body: BodyParams = Field(default_factory=BodyParams)
    cpg: CPGParams = Field(default_factory=CPGParams)
    hydro: HydroTable = Field(default_factory=HydroTable)
    joints: dict[str, JointBuild] = Field(default_factory=_table2)
    conventions: ModelConventions = Field(default_factory=ModelConventions)

    # ---- conversions -------------------------------------------------------------
    def tail_beat_frequency(self, omega: float) -> float:
        """Tail-beat frequency (Hz) for the robot's CPG setting omega."""
        return float(omega) * self.conventions.omega_to_frequency_ratio

    def spring_stiffness(self, ks_gmm_per_deg: float | None) -> float | None:
        """Total restoring stiffness on J3 in N*m/rad (springs_per_joint * Ks), None = rigid."""
        if ks_gmm_per_deg is None:
            return None
        if not math.isfinite(ks_gmm_per_deg) or ks_gmm_per_deg < 0:
            raise ValueError(f"Ks={ks_gmm_per_deg} g*mm/deg must be >= 0 (or null for rigid)")
        return self.conventions.springs_per_joint * ks_gmm_per_deg * (
            self.conventions.ks_unit_nm_per_rad
        )

    def joint(self, name: str) -> JointBuild:
        """One build by name; ValueError naming the known ones."""
        return joint_build(self.joints, name)

    # ---- I/O ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, data: dict) -> FishParams:
        return cls.model_validate(data)

    def save(self, path: str | Path) -> Path:
        """Save as JSON (``.json``) or YAML (``.yaml``/``.yml``), atomically."""
        from pipeline.io import atomic_write_mapping

        return atomic_write_mapping(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> FishParams:
        """Load from JSON or YAML; a partial file overrides the defaults key by key."""
        path = Path(path)
        text = path.read_text()
        data = yaml.safe_load(text) if path.suffix in (".yaml", ".yml") else json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: parameter file must hold a mapping")
        return cls.model_validate(data)
