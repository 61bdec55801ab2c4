"""The data contract (``/work/shared/CONTRACT.md``) as code: sidecar schema and column names.

Every stage that reads a video folder goes through this module, so the folder layout,
the sidecar keys and the CSV column names live in exactly one place.

* :class:`Sidecar` / :class:`Calibration` -- pydantic v2 models of ``<trial_id>.json``,
  strict (no silent type coercion, no NaN) and closed (``extra="forbid"``).
* :func:`load_sidecar` -- reads and validates a sidecar; any problem raises
  :class:`pipeline.io.PipelineError` with ONE line naming the file, the key and the fix.
* :func:`save_sidecar` -- atomic write.
* :func:`list_trials` -- pairs the videos of a folder with their sidecars; a video
  without a sidecar is an *error entry*, never silently dropped.
* :data:`TRACK_COLUMNS`, :data:`STATE_COLUMNS`, :data:`TRUTH_COLUMNS`,
  :data:`QUALITY_FLAGS` -- the contract's CSV columns.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import pandas as pd
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from pipeline.io import PipelineError, atomic_write_json

# --------------------------------------------------------------------------------------
# Column names and flags
# --------------------------------------------------------------------------------------

#: ``results/tracks/<trial_id>.csv``: per frame, head-link CM, heading, fin tip, flag.
TRACK_COLUMNS: list[str] = ["t", "x0", "y0", "theta0", "xt", "yt", "quality"]
#: optional track columns a tracker may add (pixel positions, blob area, match score).
TRACK_OPTIONAL_COLUMNS: list[str] = ["frame", "u0", "v0", "ut", "vt", "area_px", "score"]

_STATE_BASE = ["x0", "y0", "vx", "vy", "f_tail"]
#: ``results/states/<trial_id>.csv``: Kalman estimate and its standard deviations.
STATE_COLUMNS: list[str] = ["t", *_STATE_BASE, *(f"{c}_std" for c in _STATE_BASE)]

#: ``truth/<trial_id>.csv`` (synthetic data only; more columns allowed).
TRUTH_COLUMNS: list[str] = [
    "t", "x0", "y0", "theta0", "phi1", "phi2", "phi3", "vx", "vy", "f_tail",
]  # fmt: skip

#: values of the track ``quality`` column.
QUALITY_FLAGS: tuple[str, ...] = ("ok", "lost", "wall", "reflection")
QUALITY_OK, QUALITY_LOST, QUALITY_WALL, QUALITY_REFLECTION = QUALITY_FLAGS

#: video container suffixes a trial folder may hold.
VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".avi", ".mkv")

#: default tank floor size, metres (long side x, short side y).
DEFAULT_TANK_SIZE_M: tuple[float, float] = (5.0, 4.0)

#: documented ranges of the sidecar numbers (CONTRACT.md, "Ranges"): generous bounds
#: that catch a typo or a wrong unit, never a real lab's value.
MAX_OMEGA = 100.0  # rad/s (paper: 18...28)
MAX_FPS = 1000.0  # frames per second
MAX_KS_GMM_PER_DEG = 10000.0  # g*mm/deg (paper table 2: 100...300)
MAX_SWIM_DEPTH_M = 2.0  # m below the corners' plane
MAX_TANK_SIDE_M = 100.0  # m
MAX_DIST_COEFF = 1000.0  # |k1|, |k2|, ... (OpenCV model)

#: the trial the paper identifies on (JN1, omega = 28, xi = 70 deg); all others validate.
IDENTIFICATION_TRIAL = {"joint": "JN1", "omega": 28.0, "xi_deg": 70.0}

# --------------------------------------------------------------------------------------
# Schema
# --------------------------------------------------------------------------------------


class _Closed(BaseModel):
    # strict: "28" is not a number, true is not a number; allow_inf_nan: JSON's NaN
    # extension is rejected; extra="forbid": a misspelt key is an error, not ignored.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


def _reject_null(v: Any) -> Any:
    # optional keys are optional by absence; an explicit null is a wrong type (contract)
    if v is None:
        raise ValueError("null is not allowed here; leave the key out instead")
    return v


def _matrix(value: list[list[float]], rows: int, cols: int, what: str) -> list[list[float]]:
    if len(value) != rows or any(len(r) != cols for r in value):
        raise ValueError(f"must be a {rows}x{cols} list of numbers ({what})")
    return value


class Calibration(_Closed):
    """Camera -> tank-plane mapping of one video (contract section ``calibration``).

    Exactly one of the two mappings is used: ``tank_corners_px`` (raw pixels of the tank
    corners at the waterline, world order (0,0), (L,0), (L,W), (0,W)) takes precedence over
    ``homography`` (undistorted pixels -> world metres) when both are given.
    """

    tank_corners_px: list[list[float]] | None = Field(
        None, description="4 [u, v] raw pixels of the tank corners at the waterline"
    )
    homography: list[list[float]] | None = Field(
        None, description="3x3, undistorted (or raw, without camera model) pixels -> metres"
    )
    camera_matrix: list[list[float]] | None = Field(None, description="3x3 intrinsics K")
    dist_coeffs: list[float] | None = Field(
        None, description="OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6 ...]]"
    )
    swim_depth_m: float = Field(0.0, ge=0.0, le=MAX_SWIM_DEPTH_M,
                                description="tracked body below corner plane, m")

    @field_validator("tank_corners_px", "homography", "camera_matrix", "dist_coeffs", mode="before")
    @classmethod
    def _no_null(cls, v: Any) -> Any:
        return _reject_null(v)

    @field_validator("tank_corners_px")
    @classmethod
    def _corners_shape(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None:
            _matrix(v, 4, 2, "four [u, v] corners")
            problem = corners_problem(v)
            if problem:
                raise ValueError(problem)
        return v

    @field_validator("homography")
    @classmethod
    def _homography_shape(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None:
            _matrix(v, 3, 3, "homography")
            if abs(np.linalg.det(np.asarray(v, float))) < 1e-300:
                raise ValueError("homography is singular")
        return v

    @field_validator("camera_matrix")
    @classmethod
    def _k_shape(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None:
            _matrix(v, 3, 3, "camera matrix")
            k = np.asarray(v, float)
            if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]):
                raise ValueError("camera matrix must be [[fx,0,cx],[0,fy,cy],[0,0,1]], fx,fy > 0")
        return v

    @field_validator("dist_coeffs")
    @classmethod
    def _dist_len(cls, v: list[float] | None) -> list[float] | None:
        # OpenCV accepts 4, 5, 8, 12 or 14 coefficients.
        if v is not None and len(v) not in (4, 5, 8, 12, 14):
            raise ValueError(
                f"must hold 4, 5, 8, 12 or 14 numbers (k1 k2 p1 p2 k3 ...), got {len(v)}"
            )
        if v is not None and max(abs(x) for x in v) > MAX_DIST_COEFF:
            raise ValueError(f"each coefficient must lie within +-{MAX_DIST_COEFF:g}")
        return v

    @model_validator(mode="after")
    def _one_mapping(self) -> Calibration:
        if self.tank_corners_px is None and self.homography is None:
            raise ValueError("needs tank_corners_px or homography")
        if self.dist_coeffs is not None and self.camera_matrix is None:
            raise ValueError("dist_coeffs given without camera_matrix")
        return self


class Sidecar(_Closed):
    """One trial's sidecar ``<trial_id>.json`` (contract section "Sidecar")."""

    trial_id: str = Field(min_length=1)
    joint: Literal["JN1", "JN2", "JN3", "JN4"]
    ks_gmm_per_deg: float | None = Field(ge=0.0, le=MAX_KS_GMM_PER_DEG,
                                         description="one spring, g*mm/deg; None rigid")
    omega: float = Field(gt=0.0, le=MAX_OMEGA,
                         description="CPG intrinsic frequency as set on the robot, rad/s")
    xi_deg: float = Field(ge=-180.0, le=180.0, description="CPG phase difference, degrees")
    role: Literal["identification", "validation"] | None = None
    fps: float | None = Field(None, gt=0.0, le=MAX_FPS,
                              description="overrides the container's frame rate")
    calibration: Calibration
    tank_size_m: list[float] = Field(default_factory=lambda: list(DEFAULT_TANK_SIZE_M))
    # which body the video shows (docs/robot.md): a robot description file, or a
    # generic body's size; neither: robot.yaml beside the videos, else the paper's robot
    robot: str | None = Field(None, min_length=1,
                              description="robot description YAML, relative to the sidecar")
    body_length_m: float | None = Field(None, gt=0.0, le=MAX_TANK_SIDE_M,
                                        description="generic body (not the robot), m")
    body_width_m: float | None = Field(None, gt=0.0, le=MAX_TANK_SIDE_M,
                                       description="generic body's width, m")

    @field_validator("role", "fps", "tank_size_m", "robot", "body_length_m", "body_width_m",
                     mode="before")  # fmt: skip
    @classmethod
    def _no_null(cls, v: Any) -> Any:
        return _reject_null(v)

    @field_validator("body_length_m")
    @classmethod
    def _generic_or_robot(cls, v: float | None, info: ValidationInfo) -> float | None:
        if v is not None and info.data.get("robot") is not None:
            raise ValueError("give either 'robot' (a description file) or 'body_length_m' "
                             "(a generic body), not both")
        return v

    @field_validator("body_width_m")
    @classmethod
    def _width_of_generic(cls, v: float | None, info: ValidationInfo) -> float | None:
        if v is None:
            return v
        length = info.data.get("body_length_m")
        if length is None:
            raise ValueError("needs body_length_m too (a generic body's width)")
        if v >= length:
            raise ValueError(f"must be smaller than body_length_m={length:g}")
        return v

    @field_validator("tank_size_m")
    @classmethod
    def _tank_size(cls, v: list[float]) -> list[float]:
        if len(v) != 2 or min(v) <= 0 or max(v) > MAX_TANK_SIDE_M:
            raise ValueError(
                f"must be [length, width] with two numbers in (0, {MAX_TANK_SIDE_M:g}] m"
            )
        return v

    @property
    def tank_length_m(self) -> float:
        return float(self.tank_size_m[0])

    @property
    def tank_width_m(self) -> float:
        return float(self.tank_size_m[1])


# --------------------------------------------------------------------------------------
# Error messages: one line, naming file, key and fix
# --------------------------------------------------------------------------------------

_FIX: dict[str, str] = {
    "trial_id": "set it to the video's file stem",
    "joint": 'use one of "JN1", "JN2", "JN3", "JN4" (paper table 2)',
    "ks_gmm_per_deg": (
        f"give ONE torsion spring's constant in g*mm/deg within 0...{MAX_KS_GMM_PER_DEG:g} "
        "(paper table 2: JN1 100, JN2 200, JN3 300), or null for the rigid JN4"
    ),
    "omega": f"give the CPG omega set on the robot in rad/s within (0, {MAX_OMEGA:g}] "
             "(paper: 18...28)",
    "xi_deg": "give the CPG phase difference xi in degrees within -180...180 "
              "(paper: 10, 40, 70)",
    "role": 'use "identification" or "validation", or leave the key out',
    "fps": f"give the frame rate within (0, {MAX_FPS:g}], or leave the key out",
    "calibration": (
        "add calibration.tank_corners_px (4 raw [u, v] pixels of the tank corners at the "
        "waterline, world order (0,0),(L,0),(L,W),(0,W)) or calibration.homography (3x3)"
    ),
    "calibration.tank_corners_px": (
        "give the 4 raw [u, v] pixels of the tank corners at the waterline in world order "
        "(0,0),(L,0),(L,W),(0,W)"
    ),
    "calibration.homography": "give a 3x3 list mapping undistorted pixels to world metres",
    "calibration.camera_matrix": "give the 3x3 intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]]",
    "calibration.dist_coeffs": (
        f"give OpenCV distortion coefficients k1 k2 p1 p2 [k3], each within "
        f"+-{MAX_DIST_COEFF:g}"
    ),
    "calibration.swim_depth_m": (
        "give the tracked body's depth below the corner plane in m, within "
        f"0...{MAX_SWIM_DEPTH_M:g}"
    ),
    "tank_size_m": (
        f"give [length, width] of the tank floor in metres, each within (0, {MAX_TANK_SIDE_M:g}], "
        "e.g. [5.0, 4.0]"
    ),
    "robot": "give the path of a robot description YAML relative to the sidecar "
             "(docs/robot.md), or leave the key out for robot.yaml / the paper's robot",
    "body_length_m": "give the length of the body in metres (a generic body, not the "
                     "modelled robot), or leave the key out",
    "body_width_m": "give the body's width in metres, smaller than body_length_m, or "
                    "leave the key out",
}

_KEYS: set[str] = set(Sidecar.model_fields) | set(Calibration.model_fields)


def _key_of(loc: tuple[Any, ...], *, keep_last: bool = False) -> str:
    """Dotted key of a pydantic error location, dropping union-member tags.

    ``keep_last`` keeps the final element even when it is no known key (the unknown key
    of an ``extra_forbidden`` error).
    """
    parts: list[str] = []
    for i, item in enumerate(loc):
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif item in _KEYS or not parts or (keep_last and i == len(loc) - 1):
            parts.append(("." if parts else "") + str(item))
        # other strings are union tags such as 'float' or 'list[...]': not keys
    return "".join(parts) or "<top level>"


def _fix_for(key: str) -> str:
    base = key.split("[", 1)[0]
    while base and base not in _FIX:
        base = base.rsplit(".", 1)[0] if "." in base else ""
    return _FIX.get(base, "see CONTRACT.md, section 'Sidecar'")


def _format_error(path: str, err: dict[str, Any]) -> str:
    kind = err["type"]
    key = _key_of(tuple(err["loc"]), keep_last=kind == "extra_forbidden")
    if kind == "missing":
        return f"{path}: key '{key}' missing; {_fix_for(key)}"
    if kind == "extra_forbidden":
        parent = key.rsplit(".", 1)[0] if "." in key else ""
        allowed = sorted(
            Calibration.model_fields if parent == "calibration" else Sidecar.model_fields
        )
        return (
            f"{path}: unknown key '{key}'; remove it or fix its spelling "
            f"(allowed: {', '.join(allowed)})"
        )
    msg = str(err["msg"]).removeprefix("Value error, ")
    got = err.get("input")
    got_txt = "" if isinstance(got, dict) else f" (got {json.dumps(got, default=str)[:60]})"
    if key == "<top level>":
        return f"{path}: {msg}; {_FIX['calibration']}"
    return f"{path}: key '{key}' invalid: {msg}{got_txt}; {_fix_for(key)}"


def sidecar_error(path: str | os.PathLike, exc: ValidationError) -> PipelineError:
    """One-line :class:`PipelineError` for the first problem of a validation error."""
    errors = exc.errors()
    # a union reports one error per member; the first is the informative one.
    line = _format_error(str(path), errors[0])
    seen = {_key_of(tuple(e["loc"]), keep_last=e["type"] == "extra_forbidden") for e in errors}
    if len(seen) > 1:
        line += f" (and {len(seen) - 1} more problem(s))"
    return PipelineError(line)


# --------------------------------------------------------------------------------------
# Load / save
# --------------------------------------------------------------------------------------


def load_sidecar(path: str | os.PathLike, *, check_stem: bool = True) -> Sidecar:
    """Read and validate a sidecar.

    Parameters
    ----------
    path
        ``<trial_id>.json``.
    check_stem : keyword-only
        require ``trial_id`` to equal the file stem (the contract's rule).

    Raises
    ------
    PipelineError
        one line naming the file, the key and the fix: missing file, invalid JSON,
        unknown / missing / mistyped key, trial_id not the file stem, non-convex corners.
    """
    p = Path(path)
    name = str(path)
    if not p.is_file():
        raise PipelineError(
            f"{name}: sidecar missing; write {p.name} next to the video "
            "(see CONTRACT.md, 'Sidecar')"
        )
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise PipelineError(
            f"{name}: not UTF-8 text ({exc.reason}); save it as UTF-8 JSON"
        ) from None
    except json.JSONDecodeError as exc:
        raise PipelineError(
            f"{name}: invalid JSON at line {exc.lineno} column {exc.colno} ({exc.msg}); "
            "fix the syntax"
        ) from None
    if not isinstance(data, dict):
        raise PipelineError(
            f"{name}: top level must be a JSON object {{...}}; wrap the keys in braces"
        )
    try:
        sidecar = Sidecar.model_validate(data)
    except ValidationError as exc:
        raise sidecar_error(name, exc) from None
    if check_stem and sidecar.trial_id != p.stem:
        raise PipelineError(
            f"{name}: key 'trial_id' is {sidecar.trial_id!r} but the file stem is {p.stem!r}; "
            f"set trial_id to {p.stem!r} or rename the files"
        )
    check_sidecar(sidecar, name)
    return sidecar


def sidecar_to_dict(sidecar: Sidecar) -> dict[str, Any]:
    """JSON-ready dict; absent optional keys are left out (``ks_gmm_per_deg`` may be null)."""
    out = sidecar.model_dump(mode="json")
    for key in ("role", "fps", "robot", "body_length_m", "body_width_m"):
        if out.get(key) is None:
            out.pop(key, None)
    out["calibration"] = {k: v for k, v in out["calibration"].items() if v is not None}
    return out


def save_sidecar(sidecar: Sidecar, path: str | os.PathLike) -> Path:
    """Write ``sidecar`` to ``path`` atomically (temporary file + ``os.replace``).

    Raises
    ------
    PipelineError
        when the file stem differs from ``sidecar.trial_id``.
    """
    p = Path(path)
    if p.stem != sidecar.trial_id:
        raise PipelineError(
            f"{p}: key 'trial_id' is {sidecar.trial_id!r} but the file stem is {p.stem!r}; "
            f"save it as {sidecar.trial_id}.json"
        )
    return atomic_write_json(p, sidecar_to_dict(sidecar))


# --------------------------------------------------------------------------------------
# Cross-key checks: joint and spring, handedness and aspect of the calibration
# --------------------------------------------------------------------------------------

#: the tank floor in the contract's world order (0,0), (L,0), (L,W), (0,W).
def _world_rect(length: float, width: float) -> np.ndarray:
    return np.array([[0, 0], [length, 0], [length, width], [0, width]], dtype=np.float64)


def _ideal_corners(sidecar: Sidecar) -> np.ndarray:
    """The tank corners in ideal pixels (lens distortion removed when a model is given).

    From ``tank_corners_px`` when given, else the image of the tank rectangle under the
    inverse of ``homography`` (which maps ideal pixels to world metres).
    """
    from pipeline.camera import apply_homography, undistort_pixels

    cal = sidecar.calibration
    if cal.tank_corners_px is not None:
        c = np.asarray(cal.tank_corners_px, float)
        if cal.camera_matrix is not None:
            dist = None if cal.dist_coeffs is None else np.asarray(cal.dist_coeffs, float)
            c = undistort_pixels(c, np.asarray(cal.camera_matrix, float), dist)
        return c
    h_inv = np.linalg.inv(np.asarray(cal.homography, float))
    return apply_homography(h_inv, _world_rect(sidecar.tank_length_m, sidecar.tank_width_m))


def _winding(c: np.ndarray) -> float:
    """Signed area of a quadrilateral in image coordinates (u right, v down).

    The contract's order seen from above (y to the left of x) gives a negative area:
    counter-clockwise on the screen.  Whatever way the camera is turned about the
    vertical, a view from above keeps this sign; a positive area is a mirrored world.
    """
    u, v = c[:, 0], c[:, 1]
    return 0.5 * float(np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v))


def implied_aspect(sidecar: Sidecar) -> float:
    """Length / width of the tank as the calibration's corners show it.

    With ``camera_matrix`` this is exact under any perspective: the world -> image
    homography ``G = s K [r1 r2 t]`` of the rectangle (L, W) scales its two columns
    alike only when the corners really span L along (0,0)->(L,0); ``|K^-1 g1| /
    |K^-1 g2|`` times L/W is the true aspect.  Without a camera model the mean lengths
    of the opposite image sides stand in (exact for a camera looking straight down).
    """
    from pipeline.camera import homography_4pt

    c = _ideal_corners(sidecar)
    length, width = sidecar.tank_length_m, sidecar.tank_width_m
    k = sidecar.calibration.camera_matrix
    if k is not None:
        g = np.linalg.solve(np.asarray(k, float),
                            homography_4pt(_world_rect(length, width), c))
        return float(np.linalg.norm(g[:, 0]) / np.linalg.norm(g[:, 1]) * length / width)
    side = np.hypot(*(np.roll(c, -1, axis=0) - c).T)
    return float((side[0] + side[2]) / (side[1] + side[3]))


def _fmt_corners(c: np.ndarray) -> str:
    return "[" + ", ".join(f"[{u:.1f}, {v:.1f}]" for u, v in c) + "]"


def _calibration_problem(sidecar: Sidecar) -> tuple[str, str] | None:
    """(key, problem; fix) of a mirrored or rotated calibration, or None."""
    cal = sidecar.calibration
    key = "calibration.tank_corners_px" if cal.tank_corners_px is not None \
        else "calibration.homography"
    c = _ideal_corners(sidecar)
    if not np.all(np.isfinite(c)):
        return key, "maps the tank outside the image plane; check the calibration"
    length, width = sidecar.tank_length_m, sidecar.tank_width_m
    if _winding(c) > 0:
        if cal.tank_corners_px is None:
            return key, (
                "maps the image to a mirrored world (y to the right of x, seen from above); "
                f"replace its second row by {width:g} x third row - second row (y -> W - y)"
            )
        raw = np.asarray(cal.tank_corners_px, float)
        # the two relabelings that undo the mirror: origin at corner 1 keeps the first
        # side as the long one, origin at corner 0 makes it the short one
        fix = raw[[1, 0, 3, 2]]
        if not math.isclose(length, width, rel_tol=1e-6):
            trial = sidecar.model_copy(update={"calibration": cal.model_copy(
                update={"tank_corners_px": fix.tolist()})})
            aspect = implied_aspect(trial)
            if abs(math.log(aspect * width / length)) > abs(math.log(length / width)):
                fix = raw[[0, 3, 2, 1]]
        return key, (
            "runs clockwise on the screen, a mirrored world (y to the right of x, seen from "
            f"above); list the corners counter-clockwise on the screen, e.g. {_fmt_corners(fix)} "
            "(world (0,0),(L,0),(L,W),(0,W), y to the left of x)"
        )
    if cal.tank_corners_px is not None:
        aspect = implied_aspect(sidecar)
        given = length / width
        # the midpoint between the given aspect and the swapped one (corners rotated by
        # one), at least 20 % for a near-square tank
        tol = max(abs(math.log(given)), math.log(1.2))
        if abs(math.log(aspect / given)) > tol:
            raw = np.asarray(cal.tank_corners_px, float)
            return key, (
                f"spans a tank of aspect {aspect:.2f} (side (0,0)->(L,0) over (L,0)->(L,W)) but "
                f"tank_size_m {[length, width]} says {given:.2f}: the corners are rotated by one "
                f"(L and W swapped); start the list one corner later, e.g. "
                f"{_fmt_corners(raw[[1, 2, 3, 0]])}, or fix tank_size_m"
                + ("" if cal.camera_matrix is not None else
                   " (a view tilted more than ~35 deg from vertical needs camera_matrix)")
            )
    return None


def check_sidecar(sidecar: Sidecar, path: str | os.PathLike) -> None:
    """Checks across keys: the joint and its spring, the calibration's order and aspect.

    Raises
    ------
    PipelineError
        one line naming the file and the key: a spring joint (JN1-JN3) without
        ``ks_gmm_per_deg``, the rigid JN4 with one, corners or a homography of a
        mirrored world (clockwise on the screen), corners rotated by one against
        ``tank_size_m``.
    """
    name = str(path)
    rigid = sidecar.joint == "JN4"
    if rigid and sidecar.ks_gmm_per_deg is not None:
        raise PipelineError(
            f"{name}: key 'ks_gmm_per_deg' is {sidecar.ks_gmm_per_deg:g} but joint JN4 is the "
            "rigid build (paper table 2); set ks_gmm_per_deg to null, or fix the joint"
        )
    if not rigid and sidecar.ks_gmm_per_deg is None:
        raise PipelineError(
            f"{name}: key 'ks_gmm_per_deg' is null but joint {sidecar.joint} has a torsion "
            "spring; give ONE spring's constant in g*mm/deg (paper table 2: JN1 100, JN2 200, "
            "JN3 300), or set joint to JN4 for the rigid build"
        )
    problem = _calibration_problem(sidecar)
    if problem is not None:
        raise PipelineError(f"{name}: key '{problem[0]}' {problem[1]}")


def check_tracks(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    """Check a tracks table: ``ok`` rows must hold a finite position.

    A row flagged ``ok`` without ``x0``/``y0`` would enter the filter as a measurement
    the tracker never made (or be dropped without a word): the flag and the numbers
    contradict each other, so the file is refused.

    Raises
    ------
    PipelineError
        one line naming the file, how many rows and the first one.
    """
    need = {"t", "x0", "y0", "quality"}
    missing = sorted(need - set(frame.columns))
    if missing:
        raise PipelineError(
            f"{path}: tracks lack column(s) {', '.join(missing)} (contract columns: "
            f"{', '.join(TRACK_COLUMNS)}); re-run the tracking stage"
        )
    ok = (frame["quality"] == QUALITY_OK).to_numpy()
    xy = frame[["x0", "y0"]].to_numpy(dtype=float, na_value=np.nan)
    bad = ok & ~np.isfinite(xy).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PipelineError(
            f"{path}: {int(bad.sum())} row(s) flagged 'ok' without a finite x0, y0 (first: "
            f"row {i}, t = {frame['t'].iloc[i]}); flag them 'lost' or re-run the tracking stage"
        )


# --------------------------------------------------------------------------------------
# Geometry checks
# --------------------------------------------------------------------------------------


def corners_problem(corners: Any) -> str | None:
    """Why four corners cannot be a tank outline, or None when they are fine.

    The tank is a convex quadrilateral in every perspective view, so the four corners in
    the contract's order must turn the same way at each vertex (a bow-tie or a
    re-entrant corner means a wrong order or a typo).
    """
    c = np.asarray(corners, float)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        return "must be four finite [u, v] points"
    edges = np.roll(c, -1, axis=0) - c
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    if lengths.min() < 1.0:
        return "has coincident corners"
    cross = (
        edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1]
        - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    )
    # relative threshold: a near-degenerate (collinear) corner is as bad as a re-entrant one.
    tol = 1e-3 * lengths * np.roll(lengths, -1)
    if not (np.all(cross > tol) or np.all(cross < -tol)):
        return "is not a convex quadrilateral in the order (0,0),(L,0),(L,W),(0,W)"
    return None


def check_frame_size(
    sidecar: Sidecar, width: int, height: int, *, path: str | os.PathLike | None = None
) -> None:
    """Check the calibration against a video's frame size.

    Raises
    ------
    PipelineError
        when a tank corner lies outside the frame (a sidecar for a different resolution)
        or the principal point of ``camera_matrix`` lies outside it.
    """
    name = str(path) if path is not None else f"{sidecar.trial_id}.json"
    cal = sidecar.calibration
    if cal.tank_corners_px is not None:
        c = np.asarray(cal.tank_corners_px, float)
        # a corner may sit a little outside a tight frame; more than 5 % means another resolution.
        mu, mv = 0.05 * width, 0.05 * height
        bad = (
            (c[:, 0] < -mu)
            | (c[:, 0] > width - 1 + mu)
            | (c[:, 1] < -mv)
            | (c[:, 1] > height - 1 + mv)
        )
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise PipelineError(
                f"{name}: key 'calibration.tank_corners_px' corner {i} {c[i].tolist()} "
                "lies outside "
                f"the {width}x{height} video frame; measure the corners on this video's resolution"
            )
    if cal.camera_matrix is not None:
        k = np.asarray(cal.camera_matrix, float)
        if not (0 <= k[0, 2] <= width and 0 <= k[1, 2] <= height):
            raise PipelineError(
                f"{name}: key 'calibration.camera_matrix' principal point ({k[0, 2]:.1f}, "
                f"{k[1, 2]:.1f}) lies outside the {width}x{height} frame; "
                "calibrate at this resolution"
            )


def default_role(sidecar: Sidecar) -> Literal["identification", "validation"]:
    """The trial's role: the sidecar's ``role``, else JN1 omega=28 xi=70 identifies."""
    if sidecar.role is not None:
        return sidecar.role
    ident = (
        sidecar.joint == IDENTIFICATION_TRIAL["joint"]
        and math.isclose(sidecar.omega, IDENTIFICATION_TRIAL["omega"], abs_tol=1e-6)
        and math.isclose(sidecar.xi_deg, IDENTIFICATION_TRIAL["xi_deg"], abs_tol=1e-6)
    )
    return "identification" if ident else "validation"


# --------------------------------------------------------------------------------------
# Folder listing
# --------------------------------------------------------------------------------------


class TrialFiles(NamedTuple):
    """One trial of a video folder; ``error`` is None or a one-line problem description."""

    trial_id: str
    video_path: Path | None
    sidecar_path: Path | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def list_trials(folder: str | os.PathLike) -> list[TrialFiles]:
    """Pair every video of ``folder`` with its sidecar, sorted by trial id.

    Problems are returned as entries with ``error`` set (video without sidecar, sidecar
    without video, two videos with one stem), so the caller reports them instead of
    dropping trials silently.  The sidecars are not parsed here (see :func:`load_sidecar`).

    Raises
    ------
    PipelineError
        when ``folder`` does not exist or holds no video at all.
    """
    root = Path(folder)
    if not root.is_dir():
        raise PipelineError(
            f"{root}: video folder not found; pass VIDEOS=<dir> holding <trial_id>.mp4 + .json"
        )
    videos: dict[str, list[Path]] = {}
    for p in sorted(root.iterdir()):
        if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES and not p.name.startswith("."):
            videos.setdefault(p.stem, []).append(p)
    sidecars = {
        p.stem: p for p in sorted(root.glob("*.json")) if p.is_file() and not p.name.startswith(".")
    }
    if not videos:
        raise PipelineError(
            f"{root}: no video (.mp4, .avi, .mkv) found; "
            "put one <trial_id>.mp4 + <trial_id>.json per trial"
        )
    out: list[TrialFiles] = []
    for stem in sorted(set(videos) | set(sidecars)):
        vids = videos.get(stem, [])
        side = sidecars.get(stem)
        if len(vids) > 1:
            names = ", ".join(v.name for v in vids)
            out.append(
                TrialFiles(
                    stem, vids[0], side, f"{root / stem}: several videos ({names}); keep one"
                )
            )
        elif not vids:
            out.append(
                TrialFiles(
                    stem, None, side, f"{side}: sidecar without video; add {stem}.mp4 or remove it"
                )
            )
        elif side is None:
            out.append(
                TrialFiles(
                    stem,
                    vids[0],
                    None,
                    f"{vids[0]}: no sidecar; write {stem}.json next to it "
                    "(see CONTRACT.md, 'Sidecar')",
                )  # fmt: skip
            )
        else:
            out.append(TrialFiles(stem, vids[0], side))
    return out
