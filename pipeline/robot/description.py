"""One description of the robot: links, outline, springs, CPG and the tracked point.

:class:`RobotDescription` holds in one validated place what the model, the virtual tank
and the tracker need to know about the robot:

* ``links`` -- per link L0 (head) .. L3 (caudal fin): mass, length, CM position ``lc``
  behind the link's front joint, areas S_x and S_y, inertia (paper table 3, SI);
* ``outline`` -- the top-view outline: width profile, joint blend, fin shape (what
  :class:`pipeline.synth.fish_shape.FishShape` draws);
* ``joints`` -- the passive-joint builds and their springs (table 2);
* ``cpg`` -- the CPG's amplitudes and coupling (table 1);
* ``tracked_point`` -- the point the tracks report as (x0, y0): the head link's CM.

The paper's robot ships as ``chen2021.yaml`` beside this module (:func:`default_robot`).
A file may hold any subset of the keys: the rest keep the paper's values, so a lab with
another outline writes only ``outline:``.

:class:`GenericBody` stands in for a recording of something that is not the modelled
robot (a real fish, another robot): its length (and width) only, from the sidecar.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from pipeline.io import PipelineError
from pipeline.model.params import (
    BodyParams,
    CPGParams,
    FishParams,
    JointBuild,
    LinkParams,
    _table2,
    _table3,
    joint_build,
)

if TYPE_CHECKING:
    from pipeline.synth.fish_shape import FishShape

#: the shipped description of the paper's robot (package data)
DEFAULT_ROBOT_FILE = Path(__file__).with_name("chen2021.yaml")
#: what a folder's description is called when it sits beside the videos
ROBOT_FILE_NAME = "robot.yaml"

#: outline fields that are lengths (scale with the robot); the others are shape numbers
_OUTLINE_LENGTHS = ("max_width", "s_max_width", "peduncle_width", "joint_blend", "fin_stalk",
                    "fin_stalk_width", "fin_lobe_s", "fin_half_span", "fin_notch_s",
                    "fin_thickness")  # fmt: skip


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class Outline(_Strict):
    """Top-view outline of the robot, metres (the fields of ``FishShape``).

    The body's full width ``w(s)`` over the arclength ``s`` from the nose is an ellipse
    up to ``max_width`` at ``s_max_width``, then a ``cos**taper_power`` taper to
    ``peduncle_width`` at J3; the outline's normals blend over +-``joint_blend`` at J1
    and J2.  The caudal fin on L3: a stalk ``fin_stalk`` long and ``fin_stalk_width``
    wide, lobe tips ``fin_lobe_s`` behind J3 and ``fin_half_span`` lateral, the fork's
    notch ``fin_notch_s`` behind J3 (``fin_style="forked"``), or a wedge
    ``fin_thickness`` wide (``"edge_on"``, a vertical fin seen from above).
    ``n_side`` and ``n_fin_edge`` are the renderer's vertex counts.
    """

    max_width: float = Field(0.10, gt=0)
    s_max_width: float = Field(0.12, gt=0)
    peduncle_width: float = Field(0.022, gt=0)
    taper_power: float = Field(0.8, gt=0)
    joint_blend: float = Field(0.015, ge=0)
    fin_stalk: float = Field(0.02, gt=0)
    fin_stalk_width: float = Field(0.016, gt=0)
    fin_lobe_s: float = Field(0.118, gt=0)
    fin_half_span: float = Field(0.075, gt=0)
    fin_notch_s: float = Field(0.074, gt=0)
    n_side: int = Field(26, ge=4)
    n_fin_edge: int = Field(8, ge=3)
    fin_style: Literal["forked", "edge_on"] = "forked"
    fin_thickness: float = Field(0.008, gt=0)

    @model_validator(mode="after")
    def _consistent(self) -> Outline:
        if self.peduncle_width > self.max_width:
            raise ValueError(f"peduncle_width={self.peduncle_width} must not exceed "
                             f"max_width={self.max_width}")  # fmt: skip
        if not self.fin_stalk < self.fin_notch_s < self.fin_lobe_s:
            raise ValueError("the fin needs fin_stalk < fin_notch_s < fin_lobe_s, got "
                             f"{self.fin_stalk}, {self.fin_notch_s}, "
                             f"{self.fin_lobe_s}")  # fmt: skip
        return self


class TrackedPoint(_Strict):
    """The point the tracks and states report as (x0, y0).

    ``behind_nose_m`` None is the head link's CM (``links[0].lc``), the contract's C0;
    a number puts it elsewhere on the head's axis.  The model's equations are written
    for C0, so only the head link L0 is supported.
    """

    link: Literal["L0"] = "L0"
    behind_nose_m: float | None = Field(None, ge=0)


def _joint_builds() -> dict[str, JointBuild]:
    return _table2()


class RobotDescription(_Strict):
    """The robot in one place; see the module docstring.  Load with :meth:`load`."""

    name: str = "chen2021"
    source: str = ""
    links: tuple[LinkParams, LinkParams, LinkParams, LinkParams] = Field(default_factory=_table3)
    outline: Outline = Field(default_factory=Outline)
    joints: dict[str, JointBuild] = Field(default_factory=_joint_builds)
    cpg: CPGParams = Field(default_factory=CPGParams)
    tracked_point: TrackedPoint = Field(default_factory=TrackedPoint)
    _file: str | None = PrivateAttr(default=None)

    @model_validator(mode="before")
    @classmethod
    def _joint_names(cls, data: Any) -> Any:
        """A build's ``name`` may be left out of a file: the key names it."""
        if isinstance(data, dict) and isinstance(data.get("joints"), dict):
            joints = {}
            for key, val in data["joints"].items():
                if isinstance(val, dict) and "name" not in val:
                    val = {"name": key, **val}
                joints[key] = val
            data = {**data, "joints": joints}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> RobotDescription:
        for key, build in self.joints.items():
            if build.name != key:
                raise ValueError(f"joints.{key}: name {build.name!r} differs from its key")
        s_end = sum(li.length for li in self.links[:3])
        if self.outline.s_max_width >= s_end:
            raise ValueError(f"outline.s_max_width={self.outline.s_max_width} must lie before "
                             f"J3 ({s_end:.3f} m behind the nose)")  # fmt: skip
        tp = self.tracked_point.behind_nose_m
        if tp is not None and tp > self.links[0].length:
            raise ValueError(f"tracked_point.behind_nose_m={tp} lies beyond the head link "
                             f"({self.links[0].length} m)")  # fmt: skip
        return self

    def __eq__(self, other: object) -> bool:
        """Same robot (the file it was read from does not count)."""
        if not isinstance(other, RobotDescription):
            return NotImplemented
        return self.model_dump() == other.model_dump()

    __hash__ = None  # type: ignore[assignment]  # holds a dict: not hashable

    # ---- what the stages read --------------------------------------------------------
    @property
    def file(self) -> str:
        """The file this description came from ('default robot' for the shipped one)."""
        return self._file or "default robot"

    @property
    def body_length_m(self) -> float:
        """Nose to fin tip along the straight chain, m (0.55 for the paper's robot)."""
        return float(sum(link.length for link in self.links))

    @property
    def width_m(self) -> float:
        """The body's largest full width, m."""
        return float(self.outline.max_width)

    @property
    def tracked_behind_nose_m(self) -> float:
        """Distance of the tracked point behind the nose along the head's axis, m."""
        tp = self.tracked_point.behind_nose_m
        return float(self.links[0].lc if tp is None else tp)

    def body_params(self) -> BodyParams:
        """The link geometry as the model's :class:`~pipeline.model.params.BodyParams`."""
        return BodyParams(links=self.links)

    def fish_shape(self) -> FishShape:
        """The outline as the renderer's :class:`~pipeline.synth.fish_shape.FishShape`."""
        from pipeline.synth.fish_shape import FishShape

        return FishShape(**self.outline.model_dump())

    def fish_params(self, base: FishParams | None = None) -> FishParams:
        """The model's full parameter set: ``base``'s (default: the defaults) with this
        robot's links, CPG and joint builds (hydrodynamics and conventions kept)."""
        base = base or FishParams()
        return base.model_copy(update={"body": self.body_params(), "cpg": self.cpg,
                                       "joints": dict(self.joints)})  # fmt: skip

    def cpg_params(self) -> CPGParams:
        """The CPG's parameters (table 1)."""
        return self.cpg

    def joints_builds(self) -> dict[str, JointBuild]:
        """The passive-joint builds by name (table 2)."""
        return dict(self.joints)

    def joint(self, name: str) -> JointBuild:
        """One build by name; ValueError naming the known ones."""
        return joint_build(self.joints, name)

    def scaled(self, factor: float, *, springs: bool = False) -> RobotDescription:
        """The robot geometrically scaled by ``factor``.

        Lengths (link lengths, CM positions, outline lengths, the tracked point) scale
        with ``factor``, areas with ``factor**2``, masses with ``factor**3`` (same
        density) and inertias with ``factor**5``.  The CPG (angles) is kept, and so are
        the springs unless ``springs``: then each build's Ks scales with ``factor**5``
        too, as the inertial and fluid torques do at the same tail-beat frequency, so
        the scaled robot moves like the original in body lengths (dynamic similarity;
        with the springs kept, a larger robot's tail is too soft to push).
        """
        f = float(factor)
        if not math.isfinite(f) or f <= 0:
            raise ValueError(f"scale factor must be a positive number, got {factor}")
        joints = self.joints
        if springs:
            joints = {k: j.model_copy(update={"ks_gmm_per_deg": None if j.rigid
                                              else j.ks_gmm_per_deg * f**5})
                      for k, j in self.joints.items()}  # fmt: skip
        links = tuple(
            LinkParams(mass=li.mass * f**3, length=li.length * f, lc=li.lc * f,
                       area_x=li.area_x * f**2, area_y=li.area_y * f**2,
                       inertia=li.inertia * f**5)
            for li in self.links
        )  # fmt: skip
        out = self.outline.model_dump()
        for key in _OUTLINE_LENGTHS:
            out[key] = out[key] * f
        tp = self.tracked_point.behind_nose_m
        tracked = self.tracked_point.model_copy(
            update={"behind_nose_m": None if tp is None else tp * f})
        return self.model_copy(update={
            "name": f"{self.name} x{f:g}", "links": links, "outline": Outline(**out),
            "tracked_point": tracked, "joints": joints})  # fmt: skip

    # ---- I/O -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready mapping (what :meth:`save` writes)."""
        return self.model_dump(mode="json")

    def save(self, path: str | Path) -> Path:
        """Save as YAML (``.yaml``/``.yml``) or JSON, atomically."""
        from pipeline.io import atomic_write_mapping

        return atomic_write_mapping(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> RobotDescription:
        """Read a description from YAML or JSON (any subset of the keys).

        Raises
        ------
        PipelineError
            one line naming the file, the first bad key and what is wrong.
        """
        p = Path(path)
        if not p.is_file():
            raise PipelineError(f"{p}: robot description not found; give the path of a YAML "
                                "file (docs/robot.md) or leave the sidecar key 'robot' out")
        try:
            text = p.read_text(encoding="utf-8")
            data = json.loads(text) if p.suffix == ".json" else yaml.safe_load(text)
        except (UnicodeDecodeError, yaml.YAMLError, json.JSONDecodeError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise PipelineError(f"{p}: not a readable YAML/JSON robot description ({first}); "
                                "fix the syntax") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise PipelineError(f"{p}: a robot description must be a mapping of keys "
                                "(name, links, outline, joints, cpg, tracked_point)")
        try:
            desc = cls.model_validate(data)
        except ValidationError as exc:
            raise PipelineError(f"{p}: {validation_line(exc)}") from None
        desc._file = str(p)
        return desc


def validation_line(exc: ValidationError) -> str:
    """The first problem of a validation error as 'key K invalid: ...' (one line)."""
    err = exc.errors()[0]
    key = ".".join(str(x) for x in err["loc"]) or "<top level>"
    msg = str(err["msg"]).removeprefix("Value error, ")
    if err["type"] == "missing":
        return f"key '{key}' missing"
    if err["type"] == "extra_forbidden":
        return f"unknown key '{key}'; remove it or fix its spelling"
    got = err.get("input")
    got_txt = "" if isinstance(got, dict | list | tuple) else f" (got {got!r})"
    return f"key '{key}' invalid: {msg}{got_txt}"


@lru_cache(maxsize=1)
def default_robot() -> RobotDescription:
    """The paper's robot, read from the shipped ``chen2021.yaml`` (cached)."""
    desc = RobotDescription.load(DEFAULT_ROBOT_FILE)
    desc._file = None  # reported as 'default robot'
    return desc


#: generic bodies: link lengths as fractions of the body length (the paper robot's
#: 0.35, 0.06, 0.03, 0.11 of 0.55 m), tracked point 0.19 / 0.55 behind the nose, full
#: width 0.10 / 0.55 of the length
GENERIC_LINK_FRACTIONS: tuple[float, float, float, float] = (0.35 / 0.55, 0.06 / 0.55,
                                                             0.03 / 0.55, 0.11 / 0.55)
GENERIC_CM_FRACTION = 0.19 / 0.55
GENERIC_WIDTH_FRACTION = 0.10 / 0.55


class GenericBody(_Strict):
    """A body that is not the modelled robot: its length and width only.

    Set by the sidecar's ``body_length_m`` (and ``body_width_m``).  The tracker sizes
    its windows from it with the paper robot's proportions
    (:data:`GENERIC_LINK_FRACTIONS`, :data:`GENERIC_CM_FRACTION`): the "head" it
    follows is the front 0.64 of the body, the tracked point lies 0.35 of the body
    length behind the nose, and the width defaults to 0.18 of the length.
    """

    length_m: float = Field(gt=0, le=100.0)
    width_m: float | None = Field(None, gt=0)
    file: str = "sidecar body_length_m"

    @model_validator(mode="after")
    def _narrower(self) -> GenericBody:
        if self.width_m is not None and self.width_m >= self.length_m:
            raise ValueError(f"body_width_m={self.width_m} must be smaller than "
                             f"body_length_m={self.length_m}")  # fmt: skip
        return self

    @property
    def body_length_m(self) -> float:
        """The body's length, m."""
        return float(self.length_m)
