"""Which body a trial shows: :func:`robot_for_sidecar`, and its size for the tracker.

Resolution order (docs/robot.md):

1. the sidecar's ``body_length_m`` (and ``body_width_m``): a :class:`GenericBody`;
2. the sidecar's ``robot``: a description file, its path relative to the sidecar;
3. a ``robot.yaml`` beside the videos (the sidecar's folder);
4. the shipped paper robot (:func:`default_robot`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.io import PipelineError
from pipeline.model.params import FishParams
from pipeline.robot.description import (
    GENERIC_CM_FRACTION,
    GENERIC_LINK_FRACTIONS,
    GENERIC_WIDTH_FRACTION,
    ROBOT_FILE_NAME,
    GenericBody,
    RobotDescription,
    default_robot,
)


def _key(sidecar: Any, name: str) -> Any:
    if isinstance(sidecar, dict):
        return sidecar.get(name)
    return getattr(sidecar, name, None)


def robot_for_sidecar(sidecar_path: str | os.PathLike | None,
                      sidecar: Any) -> RobotDescription | GenericBody:  # fmt: skip
    """The body of a trial, from its sidecar (see the module docstring for the order).

    Parameters
    ----------
    sidecar_path
        the sidecar's file: relative ``robot`` paths and ``robot.yaml`` are looked up
        beside it (None: the working directory, and no ``robot.yaml`` lookup).
    sidecar
        the validated :class:`~pipeline.contract.Sidecar` (or its dict).

    Raises
    ------
    PipelineError
        one line naming the file: a named robot file missing or invalid.
    """
    folder = None if sidecar_path is None else Path(sidecar_path).parent
    where = "the sidecar" if sidecar_path is None else str(sidecar_path)
    length = _key(sidecar, "body_length_m")
    if length is not None:
        try:
            return GenericBody(length_m=length, width_m=_key(sidecar, "body_width_m"),
                               file=f"{where} (body_length_m)")
        except ValueError as exc:
            raise PipelineError(f"{where}: body_length_m/body_width_m invalid "
                                f"({str(exc).splitlines()[-1].strip()}); give the body's "
                                "length and width in metres, width < length") from None
    named = _key(sidecar, "robot")
    if named is not None:
        p = Path(named)
        if not p.is_absolute() and folder is not None:
            p = folder / p
        if not p.is_file():
            raise PipelineError(f"{where}: key 'robot' names {p}, which does not exist; give "
                                "the description's path relative to the sidecar")
        return RobotDescription.load(p)
    if folder is not None and (folder / ROBOT_FILE_NAME).is_file():
        return RobotDescription.load(folder / ROBOT_FILE_NAME)
    return default_robot()


@dataclass(frozen=True)
class BodySize:
    """What the tracker needs of a body: lengths and width (m) and where they came from.

    Attributes
    ----------
    length_m, width_m : nose to fin tip and largest full width.
    link_lengths_m : head, L1, L2, fin (a generic body: the robot's proportions).
    head_cm_m : the tracked point's distance behind the nose.
    file : the file that set the size (a robot YAML, the sidecar, or 'default robot').
    generic : True for a :class:`GenericBody`.
    """

    length_m: float
    width_m: float
    link_lengths_m: tuple[float, float, float, float]
    head_cm_m: float
    file: str
    generic: bool


def body_size(body: RobotDescription | GenericBody) -> BodySize:
    """The tracker's view of a body (see :class:`BodySize`)."""
    if isinstance(body, GenericBody):
        L = body.body_length_m
        width = GENERIC_WIDTH_FRACTION * L if body.width_m is None else float(body.width_m)
        links = tuple(float(f * L) for f in GENERIC_LINK_FRACTIONS)
        return BodySize(length_m=L, width_m=width, link_lengths_m=links,  # type: ignore[arg-type]
                        head_cm_m=GENERIC_CM_FRACTION * L, file=body.file, generic=True)
    geo = body.body_params()
    return BodySize(length_m=float(geo.body_length), width_m=body.width_m,
                    link_lengths_m=tuple(float(li.length) for li in body.links),  # type: ignore[arg-type]
                    head_cm_m=body.tracked_behind_nose_m, file=body.file, generic=False)


#: the stages that fit or run the robot's model
MODEL_STAGES = "identification, validation and gap"


def _sidecar_dicts(videos_dir: str | os.PathLike) -> list[tuple[Path, dict]]:
    """(path, mapping) of the folder's readable JSON files (unreadable ones are the
    trial's own loading's to report)."""
    out = []
    for p in sorted(Path(videos_dir).glob("*.json")):
        if p.name.startswith("."):
            continue
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if isinstance(data, dict):
            out.append((p, data))
    return out


def require_robot(videos_dir: str | os.PathLike) -> None:
    """Refuse a folder of generic bodies: the model stages need a robot description.

    Raises
    ------
    PipelineError
        one line naming the first sidecar with ``body_length_m`` (and how many there are).
    """
    generic = [p for p, data in _sidecar_dicts(videos_dir)
               if data.get("body_length_m") is not None]
    if generic:
        more = f" (and {len(generic) - 1} more sidecar(s))" if len(generic) > 1 else ""
        raise PipelineError(
            f"{generic[0]}: a generic body (body_length_m){more}: the {MODEL_STAGES} stages "
            "need a robot description; give the sidecar key 'robot' or a robot.yaml beside "
            "the videos instead (docs/robot.md), or stop after tracking and estimation")


def folder_params(videos_dir: str | os.PathLike, base: FishParams | None = None) -> FishParams:
    """The model parameters of a folder's robot: ``base`` (default: the defaults) with
    the links, CPG and builds of the robot its sidecars name (:func:`robot_for_sidecar`).

    Raises
    ------
    PipelineError
        one line: a generic body (:func:`require_robot`), or sidecars naming different
        robots (a folder is one robot: the model stages fit one parameter set).
    """
    require_robot(videos_dir)
    robots: dict[str, tuple[Path, RobotDescription]] = {}
    for p, data in _sidecar_dicts(videos_dir):
        if "calibration" not in data:
            continue  # not a sidecar (e.g. robot.json)
        robot = robot_for_sidecar(p, data)
        if isinstance(robot, RobotDescription):
            robots.setdefault(robot.model_dump_json(), (p, robot))
    if len(robots) > 1:
        (p1, _), (p2, _) = list(robots.values())[:2]
        raise PipelineError(f"{p2}: names another robot than {p1}; the model stages fit one "
                            "robot per folder: split the folder by robot")
    robot = next(iter(robots.values()))[1] if robots else default_robot()
    return robot.fish_params(base)
