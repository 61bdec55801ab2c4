"""Import tracks from other trackers (TRex, idtracker.ai, DeepLabCut) into our tracks format.

A lab that already tracks its robot fish with one of these tools can feed the result to
our estimation and identification stages.  Each importer is a pure function returning
the contract's tracks table (``t, x0, y0, theta0, xt, yt, quality`` plus ``frame``), in
tank metres: the source pixels go through the trial's sidecar calibration
(:meth:`pipeline.camera.CameraModel.pixel_to_world`: lens undistortion, then the corner
homography, then the swim-depth correction).  Frames the source has no data for are
``quality = "lost"`` with NaN coordinates; nothing is interpolated or invented.  Frames
missing from a source that numbers its frames (gaps in ``frame``) are added as lost rows,
so the table has one row per video frame.

Source layouts
--------------
TRex (https://trex.run/docs/formats.html; ``mooch443/trex`` ``docs/formats.rst`` and
``tracking/Export.cpp``)
    one file per individual, ``data/<video>_fish<N>.npz`` (``_id<N>`` with the newer
    default ``individual_prefix``), or the same columns as CSV (a leading ``frame``
    column, often ``frame`` twice; headers carry the unit TRex's ``output_annotations``
    give them, ``X#wcentroid (cm)``, ``SPEED#wcentroid (cm/s)``: read as name and unit,
    cm/mm/m converted to cm, px taken as pixels).  Arrays used: ``X#wcentroid``/
    ``Y#wcentroid`` (body centre; also ``#centroid``, ``#pcentroid``) or ``X``/``Y``
    (head, needs postures), ``ANGLE`` (rad from the image x axis, image y down),
    ``frame``, ``time`` (s from the video start), ``missing`` (1 = no data).  X/Y are
    in **cm** = px * ``cm_per_pixel``; newer npz files store ``cm_per_pixel`` and
    ``frame_rate`` arrays, CSV files do not (give
    ``cm_per_pixel``: TRex's ``meta_real_width`` / video width, or ``units="px"``).
    Unavailable metrics are ``inf`` (or NaN).
idtracker.ai (idtracker.ai docs "Trajectory files"; ``idtrackerai`` ``trajectories_to_csv``)
    ``session_<name>/trajectories/{with_gaps,without_gaps,validated}.npy`` (older
    releases: ``trajectories.npy``, ``trajectories_wo_gaps.npy``): a pickled dict
    (``np.load(..., allow_pickle=True).item()``) with ``trajectories`` of shape
    (n_frames, n_animals, 2) in px, NaN where an animal was not located, and
    ``frames_per_second``, ``body_length``, ``id_probabilities``, ...  Its CSV export:
    idtracker.ai <= 4 ``<stem>.trajectories.csv`` beside the ``.npy``, header
    ``# x1,y1,...`` (numpy's comment mark), ``<stem>.attributes.json``; 5.0/5.1
    ``<stem>/<stem>.trajectories.csv`` and ``<stem>/<stem>.attributes.json``; >= 5.2
    ``<stem>_csv/trajectories.csv`` (optionally a leading ``seconds`` column) and
    ``attributes.json``; NaN written as ``nan``; the attributes hold
    ``frames_per_second``.  Animal ``k`` is the columns ``xk, yk`` by name.
    idtracker.ai gives the blob centroid only: ``theta0``, ``xt``, ``yt`` are NaN.
DeepLabCut (DLC docs "How do DLC video predictions look?")
    ``<video>DLC_<net>.h5`` (the default output, key ``df_with_missing``; read through
    pandas, which needs PyTables: ``pip install tables``) or ``.csv``: three header rows
    ``scorer`` / ``bodyparts`` / ``coords`` (``x, y, likelihood`` per body part;
    multi-animal projects add an ``individuals`` row after ``scorer``) and the frame
    index in the first column, pixels.  The nose (or
    snout) gives, with a second head point behind it, the heading; the head-link centre
    of mass is the point ``nose_offset_m`` (0.19 m, paper table 3 ``l_c,0``) behind the
    nose along that axis; the tail tip gives the fin tip.  Points with likelihood below
    ``p_cutoff`` are missing.  The body parts chosen by name are reported.

Checks
    A CSV whose last line has no line end was cut short: that line is dropped and a
    warning says so (a UTF-8 byte-order mark is accepted).  The CLI warns, with counts,
    when imported positions lie outside the sidecar's tank (:func:`outside_tank`); notes
    and warnings are one line each on stderr, errors one line and exit status 2.

Heading
    ``theta0`` is always computed from two points mapped to the world (the pixel -> world
    map flips orientation, image y is down and world y is up), never by transforming an
    angle.  It is unwrapped within runs of consecutive valid frames.

Time base
    ``t = frame / fps`` with the sidecar's ``fps`` when it has one (it overrides the
    container's rate, contract), else the ``fps`` argument, else the source's own time
    column (TRex ``time``; idtracker.ai CSV ``seconds`` only without a known frame rate,
    being rounded to 1 ms) when it is finite and strictly increasing, else the source's
    frame rate (TRex ``frame_rate``, idtracker.ai ``frames_per_second``).

CLI::

    python -m pipeline.vision.importers {trex,idtracker,dlc} SOURCE --sidecar X.json \\
        --out results/tracks/<trial_id>.csv [options]
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.camera import CameraModel
from pipeline.contract import QUALITY_OK, Sidecar, load_sidecar
from pipeline.io import PipelineError, atomic_write_csv, provenance
from pipeline.vision._import_files import (
    DLC_HEAD2,
    DLC_NOSE,
    DLC_TAIL,
    Notes,
    idtracker_file,
    pick_part,
    read_dlc,
    read_idtracker,
    read_trex,
    trex_to_cm,
)
from pipeline.vision._import_tracks import (
    _as_sidecar,
    _assemble,
    _fps_for,
    _frames,
    _heading,
    _world,
)

__all__ = [
    "DEFAULT_NOSE_OFFSET_M",
    "DEFAULT_P_CUTOFF",
    "import_dlc",
    "import_idtracker",
    "import_trex",
    "main",
    "outside_tank",
]

#: head-link CM behind the nose, m (paper table 3, ``l_c,0`` of L0).
DEFAULT_NOSE_OFFSET_M = 0.19
#: DeepLabCut likelihood below which a point counts as missing (DLC's own default 0.6).
DEFAULT_P_CUTOFF = 0.6
#: pixel step used to turn a TRex image angle into a second point, px.
_ANGLE_STEP_PX = 5.0


# ======================================================================================
# shared helpers
# ======================================================================================


def outside_tank(df: pd.DataFrame, side: Sidecar, *, tol_m: float = 1e-6) -> tuple[int, int]:
    """(ok positions outside the tank, ok positions): ``x0, y0`` beyond the sidecar's
    ``[0, L] x [0, W]`` (the rectangle its corners or homography map to) by more than
    ``tol_m``.  Many outside point at a wrong calibration, cm_per_pixel, nose offset or
    animal; the importer still writes them (it never invents or drops data).
    """
    ok = (df["quality"] == QUALITY_OK).to_numpy()
    x, y = df["x0"].to_numpy(float)[ok], df["y0"].to_numpy(float)[ok]
    out = ((x < -tol_m) | (x > side.tank_length_m + tol_m)
           | (y < -tol_m) | (y > side.tank_width_m + tol_m))  # fmt: skip
    return int(out.sum()), int(ok.sum())


def _finite_or_nan(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    return np.where(np.isfinite(a), a, np.nan)


# ======================================================================================
# TRex
# ======================================================================================

_TREX_SOURCES = ("wcentroid", "centroid", "pcentroid", "head")


def _trex_file(path: Path, individual: int | str) -> Path:
    if not path.is_dir():
        return path
    ind = str(individual)
    pat = re.compile(rf"(?:^|_)(?:fish|id|[A-Za-z]+){re.escape(ind)}$")
    hits = sorted(
        p for p in path.iterdir()
        if p.suffix.lower() in (".npz", ".csv") and "_posture_" not in p.name
        and pat.search(p.stem)
    )  # fmt: skip
    npz = [p for p in hits if p.suffix.lower() == ".npz"]
    hits = npz or hits
    if len(hits) != 1:
        what = "no" if not hits else f"{len(hits)}"
        raise PipelineError(
            f"{path}: {what} TRex file(s) for individual {ind} (looked for *_fish{ind}.npz, "
            f"*_id{ind}.npz or .csv); pass the file itself as SOURCE"
        )
    return hits[0]


def _scalar(d: dict[str, np.ndarray], key: str) -> float | None:
    if key not in d:
        return None
    a = np.asarray(d[key], float).ravel()
    return float(a[0]) if a.size and np.isfinite(a[0]) and a[0] > 0 else None


def _trex_position(src: str, d: dict[str, np.ndarray], position: str) -> tuple[str, str, str]:
    """(TRex point name, X field, Y field) to read, ``position`` or the first present."""
    if position not in ("auto", *_TREX_SOURCES):
        raise PipelineError(
            f"{src}: unknown position {position!r}; use auto or one of {', '.join(_TREX_SOURCES)}"
        )
    names = list(_TREX_SOURCES) if position == "auto" else [position]
    for name in names:
        kx, ky = ("X", "Y") if name == "head" else (f"X#{name}", f"Y#{name}")
        if name == "head" and "X#head" in d and "Y#head" in d:
            kx, ky = "X#head", "Y#head"
        if kx in d and ky in d:
            return name, kx, ky
    half = [k for k in d if re.fullmatch(r"[XY](#\w+)?", k)]
    if half:
        other = {"X": "Y", "Y": "X"}
        k = half[0]
        raise PipelineError(
            f"{src}: the export has {k} but no {other[k[0]]}{k[1:]} (output_fields lists "
            f"{k[0]} alone); add {other[k[0]]} to output_fields and export again"
        )
    raise PipelineError(
        f"{src}: not a TRex export (no X#wcentroid/Y#wcentroid or X/Y fields; found "
        f"{', '.join(sorted(d)[:8]) or 'nothing'}); export with X and Y in output_fields"
    )


def _trex_pixels(
    src: str, keys: tuple[str, str], xy: tuple[np.ndarray, np.ndarray],
    header: tuple[str | None, str | None], units: str, factor: float | None,
    given: float | None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """TRex positions -> pixels: the header's unit (``X#wcentroid (cm)``) if any, else
    ``units``; cm (TRex's px * ``cm_per_pixel``) divided by ``factor``."""
    if given is not None and (not math.isfinite(given) or given <= 0):
        raise PipelineError(f"{src}: cm_per_pixel {given!r} must be a positive number")
    if units not in ("auto", "cm", "px"):
        raise PipelineError(f"{src}: unknown units {units!r}; use auto, cm or px")
    x, y = xy
    if header[0] is not None or header[1] is not None:
        per = [trex_to_cm(src, k, u) for k, u in zip(keys, header, strict=True)]
        if (per[0] is None) != (per[1] is None):
            raise PipelineError(
                f"{src}: {keys[0]} is in {header[0]} but {keys[1]} in {header[1]}; export again"
            )
        said = "px" if per[0] is None else "cm"
        if units != "auto" and units != said:
            raise PipelineError(
                f"{src}: --units {units} contradicts the header ({keys[0]} ({header[0]})); "
                "drop --units"
            )
        units = said
        if per[0] is not None:
            x, y = x * per[0], y * per[1]  # to cm
    if units == "px":
        return x, y
    if factor is None:
        raise PipelineError(
            f"{src}: TRex positions are in cm and this file does not store cm_per_pixel; "
            "give --cm-per-pixel (TRex's setting: meta_real_width / video width in px, "
            "meta_real_width 30 cm by default) or --units px if you exported pixels"
        )
    return x / factor, y / factor


def import_trex(
    path: str | os.PathLike, sidecar: Sidecar | str | os.PathLike, *,
    individual: int | str = 0, fps: float | None = None, units: str = "auto",
    cm_per_pixel: float | None = None, position: str = "auto",
    cm_offset_m: float | None = None,
) -> pd.DataFrame:  # fmt: skip
    """Tracks table from a TRex per-individual export (``.npz`` or ``.csv``).

    Parameters
    ----------
    path
        ``<video>_fish<N>.npz`` / ``_id<N>.npz`` / ``.csv``, or the ``data`` folder
        (then ``individual`` picks the file).
    sidecar
        the trial's sidecar (path or validated :class:`~pipeline.contract.Sidecar`).
    individual : keyword-only
        individual number when ``path`` is a folder.
    fps : keyword-only
        frame rate when the sidecar has none (see module doc, "Time base").
    units : keyword-only
        ``"cm"`` (TRex's convention: px * ``cm_per_pixel``), ``"px"``, or ``"auto"``: cm
        when the file stores ``cm_per_pixel`` (newer npz) or ``cm_per_pixel`` is given,
        else an error asking for one of them.
    cm_per_pixel : keyword-only
        TRex's ``cm_per_pixel`` setting; overrides the value stored in the file.
    position : keyword-only
        which TRex point to use: ``"wcentroid"``, ``"centroid"``, ``"pcentroid"``,
        ``"head"`` (``X``/``Y``, needs postures), or ``"auto"`` (the first present, in
        that order).
    cm_offset_m : keyword-only
        distance (m) from that point forward along the heading to the head-link centre of
        mass; default ``-0.19`` for ``"head"`` (the nose) and 0 for the centroids.

    Returns
    -------
    pandas.DataFrame
        ``t, x0, y0, theta0, xt, yt, quality, frame``; ``xt, yt`` are NaN (TRex's main
        export has no fin tip).

    Raises
    ------
    PipelineError
        unreadable file, wrong layout, no finite position, unknown units, sidecar invalid.
    """
    side, _ = _as_sidecar(sidecar)
    file = _trex_file(Path(path), individual)
    src = str(file)
    d, header_units, notes = read_trex(file)
    name, kx, ky = _trex_position(src, d, position)
    x = np.asarray(d[kx], float).ravel()
    y = np.asarray(d[ky], float).ravel()
    n = len(x)
    if len(y) != n:
        raise PipelineError(f"{src}: {kx} and {ky} differ in length; export again")
    factor = cm_per_pixel if cm_per_pixel is not None else _scalar(d, "cm_per_pixel")
    x, y = _trex_pixels(src, (kx, ky), (x, y), (header_units[kx], header_units[ky]),
                        units, factor, cm_per_pixel)  # fmt: skip
    uv = np.c_[_finite_or_nan(x), _finite_or_nan(y)]
    if "missing" in d and len(np.ravel(d["missing"])) == n:
        miss = np.asarray(d["missing"], float).ravel()
        uv[~(np.isfinite(miss) & (miss == 0))] = np.nan  # interpolated values are not data
    frame = _frames(src, d.get("frame"), n)
    # heading: image angle -> a second pixel point, both mapped to the world
    cam = CameraModel.from_sidecar(side)
    theta = None
    if "ANGLE" in d and len(np.ravel(d["ANGLE"])) == n:
        ang = _finite_or_nan(np.ravel(d["ANGLE"]))
        ahead = uv + _ANGLE_STEP_PX * np.c_[np.cos(ang), np.sin(ang)]
        theta = _heading(_world(cam, ahead), _world(cam, uv))
    offset = (
        (-DEFAULT_NOSE_OFFSET_M if name == "head" else 0.0)
        if cm_offset_m is None
        else float(cm_offset_m)
    )
    if offset != 0.0 and theta is None:
        raise PipelineError(
            f"{src}: a head-CM offset needs ANGLE; export ANGLE or use a centroid position"
        )
    use_fps, st = _fps_for(
        src, side, fps, _scalar(d, "frame_rate"), d.get("time") if "time" in d else None
    )
    if st is not None:
        st = np.ravel(st)
    return _assemble(
        src, cam, frame, fps=use_fps, source_time=st, point_px=uv, theta=theta,
        offset_m=offset, notes=notes,
        empty_fix="check that the file holds the right individual and was exported after "
        "tracking (TRex writes inf where it has no data)",
    )  # fmt: skip


# ======================================================================================
# idtracker.ai
# ======================================================================================

def import_idtracker(
    path: str | os.PathLike, sidecar: Sidecar | str | os.PathLike, *,
    individual: int = 0, fps: float | None = None,
) -> pd.DataFrame:  # fmt: skip
    """Tracks table from idtracker.ai trajectories (``.npy`` dict or ``trajectories.csv``).

    Parameters
    ----------
    path
        a trajectories ``.npy`` (with or without gaps, validated), its CSV export (the
        layouts of idtracker.ai <= 4, 5.0/5.1 and >= 5.2, see
        :func:`pipeline.vision._import_files.idtracker_file`), or the ``session_<name>`` /
        ``trajectories`` folder (then ``.npy`` before CSV, never-interpolated files first:
        ``validated``, ``with_gaps``/``trajectories``, then ``without_gaps``).
    sidecar
        the trial's sidecar (path or validated :class:`~pipeline.contract.Sidecar`).
    individual : keyword-only
        0-based animal index: animal ``individual + 1`` of idtracker.ai (CSV columns
        ``x<individual+1>``, ``y<individual+1>`` by name).
    fps : keyword-only
        frame rate when the sidecar has none (see module doc, "Time base").

    Returns
    -------
    pandas.DataFrame
        ``t, x0, y0, theta0, xt, yt, quality, frame``; ``x0, y0`` are the blob centroid,
        ``theta0, xt, yt`` NaN (idtracker.ai gives no orientation or tail).

    Raises
    ------
    PipelineError
        unreadable file, wrong layout, individual out of range, no finite position,
        sidecar invalid.
    """
    side, _ = _as_sidecar(sidecar)
    file = idtracker_file(Path(path))
    src = str(file)
    pos, fps_meta, seconds, notes = read_idtracker(file)
    num = int(individual) + 1  # idtracker.ai numbers its animals from 1
    if num not in pos:
        have = sorted(pos)
        raise PipelineError(
            f"{src}: individual {individual} (idtracker.ai's animal {num}, CSV columns x{num}, "
            f"y{num}) not in the file (it has animal(s) {_ranges(have)}: --individual "
            f"{_ranges([h - 1 for h in have])}); fix --individual"
        )
    uv = np.where(np.isfinite(pos[num]), pos[num], np.nan)
    n = len(uv)
    frame = np.arange(n, dtype=np.int64)
    # the CSV 'seconds' column is frame / frames_per_second rounded to 1 ms: the exact
    # frame rate wins when it is known
    use_fps, st = _fps_for(src, side, fps, fps_meta, seconds if fps_meta is None else None)
    cam = CameraModel.from_sidecar(side)
    return _assemble(
        src, cam, frame, fps=use_fps, source_time=st, point_px=uv, theta=None, notes=notes,
        empty_fix=f"animal {num} was never located; check --individual",
    )  # fmt: skip


def _ranges(nums: Sequence[int]) -> str:
    """``[0, 1, 2, 4]`` -> ``"0-2, 4"``."""
    out: list[str] = []
    for v in nums:
        if out and v == int(out[-1].split("-")[-1]) + 1:
            out[-1] = f"{out[-1].split('-')[0]}-{v}"
        else:
            out.append(str(v))
    return ", ".join(out)


# ======================================================================================
# DeepLabCut
# ======================================================================================

def import_dlc(
    path: str | os.PathLike, sidecar: Sidecar | str | os.PathLike, *,
    individual: int | str = 0, fps: float | None = None,
    nose: str | None = None, head: str | None = None, tail: str | None = None,
    p_cutoff: float = DEFAULT_P_CUTOFF, nose_offset_m: float = DEFAULT_NOSE_OFFSET_M,
) -> pd.DataFrame:  # fmt: skip
    """Tracks table from a DeepLabCut ``.h5`` or CSV (single- or multi-animal).

    Parameters
    ----------
    path
        ``<video>DLC_<net>.h5`` (DeepLabCut's default output; read through pandas, needs
        PyTables) or ``.csv`` (3 header rows; multi-animal: 4).
    sidecar
        the trial's sidecar (path or validated :class:`~pipeline.contract.Sidecar`).
    individual : keyword-only
        multi-animal files: the individual's name or 0-based index.
    fps : keyword-only
        frame rate when the sidecar has none (DLC files carry no time).
    nose, head, tail : keyword-only
        body-part names of the nose (snout), a second head point behind it and the tail
        (fin) tip; default: found by common names (``nose``/``snout``...,
        ``head``/``neck``..., ``tail_tip``/``fin_tip``...).
    p_cutoff : keyword-only
        likelihood below which a point is missing (default 0.6).
    nose_offset_m : keyword-only
        head-link centre of mass behind the nose along the head axis, m (default 0.19).

    Returns
    -------
    pandas.DataFrame
        ``t, x0, y0, theta0, xt, yt, quality, frame``; a frame is lost when the nose or
        the second head point is missing; the fin tip alone may be NaN in an ok frame.
        ``df.attrs["notes"]`` says which body parts were chosen by name (and warns of a
        file cut short).

    Raises
    ------
    PipelineError
        unreadable file, wrong layout, unknown body part, no finite position, no fps,
        sidecar invalid.
    """
    side, _ = _as_sidecar(sidecar)
    file = Path(path)
    src = str(file)
    if not 0.0 <= p_cutoff <= 1.0:
        raise PipelineError(f"{src}: p_cutoff {p_cutoff!r} must lie in [0, 1]")
    df, notes = read_dlc(file)
    sub = df[_dlc_individual(df, individual, src)]
    p_nose, p_head, p_tail, notes = _dlc_parts(sub, nose, head, tail, src, notes)
    uv_nose = _dlc_points(sub, p_nose, p_cutoff, src)
    uv_head = _dlc_points(sub, p_head, p_cutoff, src)
    uv_tail = _dlc_points(sub, p_tail, p_cutoff, src) if p_tail is not None else None
    try:
        idx = pd.to_numeric(pd.Series(df.index), errors="raise").to_numpy(float)
        frame_in: np.ndarray | None = idx
    except (ValueError, TypeError):
        frame_in = None  # labelled-frame paths as index: use row numbers
    frame = _frames(src, frame_in, len(df))
    use_fps, st = _fps_for(src, side, fps, None, None)
    cam = CameraModel.from_sidecar(side)
    theta = _heading(_world(cam, uv_nose), _world(cam, uv_head))
    return _assemble(
        src,
        cam,
        frame,
        fps=use_fps,
        source_time=st,
        point_px=uv_nose,
        theta=theta,
        offset_m=-float(nose_offset_m),
        tip_px=uv_tail,
        notes=notes,
        empty_fix=f"{p_nose!r} and {p_head!r} are never both at likelihood >= --p-cutoff "
        f"{p_cutoff:g}; lower --p-cutoff or name other parts with --nose/--head",
    )


def _dlc_individual(df: pd.DataFrame, individual: int | str, src: str) -> str:
    """The column level-0 key of ``individual`` (a name in the file, or a 0-based index)."""
    inds = list(dict.fromkeys(df.columns.get_level_values(0)))
    if isinstance(individual, str) and individual in inds:
        return individual
    try:
        return inds[int(individual)]
    except (ValueError, IndexError):
        raise PipelineError(
            f"{src}: individual {individual!r} not in the file (has "
            f"{', '.join(inds)}); fix --individual"
        ) from None


def _dlc_parts(sub: pd.DataFrame, nose: str | None, head: str | None, tail: str | None,
               src: str, notes: Notes) -> tuple[str, str, str | None, Notes]:
    """The nose, second head point and tail tip body parts of one individual's table
    (given, or chosen by common names; no tail tip is allowed), and ``notes`` with one
    note naming those chosen by name."""
    parts = list(dict.fromkeys(sub.columns.get_level_values(0)))
    p_nose = pick_part(parts, nose, DLC_NOSE, "nose", src, required=True)
    p_head = pick_part(parts, head, DLC_HEAD2, "head", src, required=True, exclude=[p_nose])
    p_tail = pick_part(
        parts, tail, DLC_TAIL, "tail", src, required=False, exclude=[p_nose, p_head]
    )
    if p_head == p_nose:
        raise PipelineError(
            f"{src}: --head must differ from --nose (both {p_nose!r}); name "
            "a second head point behind the nose"
        )
    picked = [f"--{role} {part}" for role, part, given in
              (("nose", p_nose, nose), ("head", p_head, head), ("tail", p_tail, tail))
              if given is None and part is not None]  # fmt: skip
    if picked:
        notes = [*notes, ("note", f"{src}: body parts chosen by name: {', '.join(picked)}"
                          f"{'' if p_tail else ' (no tail tip found)'} (the file has "
                          f"{len(parts)}); name others with --nose/--head/--tail")]  # fmt: skip
    return p_nose, p_head, p_tail, notes


def _dlc_points(sub: pd.DataFrame, part: str, p_cutoff: float, src: str) -> np.ndarray:
    """Pixels (n, 2) of one body part; NaN rows where its likelihood is below ``p_cutoff``
    or a coordinate is not finite."""
    cols = sub[part]
    if "x" not in cols or "y" not in cols:
        raise PipelineError(f"{src}: body part {part!r} lacks x/y columns; export again")
    xy = np.c_[
        pd.to_numeric(cols["x"], errors="coerce"), pd.to_numeric(cols["y"], errors="coerce")
    ].astype(float)
    if "likelihood" in cols:
        lk = pd.to_numeric(cols["likelihood"], errors="coerce").to_numpy(float)
        xy[~(lk >= p_cutoff)] = np.nan
    xy[~np.isfinite(xy).all(axis=1)] = np.nan
    return xy


# ======================================================================================
# CLI
# ======================================================================================


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.vision.importers",
        description="Convert tracks of TRex, idtracker.ai or DeepLabCut into the pipeline's "
        "tracks CSV (tank metres through the sidecar calibration).",
        epilog="Source layouts" + __doc__.split("Source layouts", 1)[1].split("CLI::", 1)[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="tool", required=True, metavar="{trex,idtracker,dlc}")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("source", help="the tool's output file (or folder)")
        p.add_argument("--sidecar", required=True, help="the trial's <trial_id>.json")
        p.add_argument("--out", required=True, help="results/tracks/<trial_id>.csv")
        p.add_argument("--fps", type=float, default=None, help="frame rate if the sidecar has none")

    p = sub.add_parser("trex", help="TRex .npz/.csv per individual")
    common(p)
    p.add_argument("--individual", default="0", help="individual number (SOURCE a folder)")
    p.add_argument("--units", choices=["auto", "cm", "px"], default="auto")
    p.add_argument("--cm-per-pixel", type=float, default=None, help="TRex's cm_per_pixel")
    p.add_argument("--position", choices=["auto", *_TREX_SOURCES], default="auto")
    p.add_argument(
        "--cm-offset",
        type=float,
        default=None,
        help="m from that point forward to the head-link CM (default: -0.19 for "
        "head, 0 for centroids)",
    )
    p = sub.add_parser("idtracker", help="idtracker.ai trajectories .npy / .csv")
    common(p)
    p.add_argument("--individual", type=int, default=0, help="0-based animal index")
    p = sub.add_parser("dlc", help="DeepLabCut .h5 (needs PyTables) or .csv")
    common(p)
    p.add_argument("--individual", default="0", help="multi-animal: name or 0-based index")
    p.add_argument("--nose", default=None, help="nose/snout body part")
    p.add_argument("--head", default=None, help="second head point behind the nose")
    p.add_argument("--tail", default=None, help="tail (fin) tip body part")
    p.add_argument("--p-cutoff", type=float, default=DEFAULT_P_CUTOFF)
    p.add_argument(
        "--nose-offset",
        type=float,
        default=DEFAULT_NOSE_OFFSET_M,
        help="head-link CM behind the nose, m",
    )
    return ap


def _individual(value: str) -> int | str:
    return int(value) if re.fullmatch(r"\d+", value) else value


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    try:
        if out.suffix.lower() != ".csv":
            raise PipelineError(f"{out}: output must be a .csv (results/tracks/<trial_id>.csv)")
        side = load_sidecar(args.sidecar)
        if out.stem != side.trial_id:
            raise PipelineError(
                f"{out}: the file stem must be the trial id {side.trial_id!r} (later stages "
                f"pair tracks and sidecar by name); use --out .../{side.trial_id}.csv"
            )
        params: dict[str, Any] = {"fps": args.fps}
        if args.tool == "trex":
            params.update(
                individual=_individual(args.individual),
                units=args.units,
                cm_per_pixel=args.cm_per_pixel,
                position=args.position,
                cm_offset_m=args.cm_offset,
            )
            df = import_trex(args.source, side, **params)
        elif args.tool == "idtracker":
            params.update(individual=args.individual)
            df = import_idtracker(args.source, side, **params)
        else:
            params.update(
                individual=_individual(args.individual),
                nose=args.nose,
                head=args.head,
                tail=args.tail,
                p_cutoff=args.p_cutoff,
                nose_offset_m=args.nose_offset,
            )
            df = import_dlc(args.source, side, **params)
        prov = provenance(
            [args.source, args.sidecar],
            stage=f"import_{args.tool}",
            trial_id=side.trial_id,
            **params,
        )
        atomic_write_csv(out, df, prov)
        for kind, text in df.attrs.get("notes", []):
            print(f"{kind}: {text}", file=sys.stderr)
        n_out, n_ok = outside_tank(df, side)
        if n_out:
            hint = "--nose-offset, " if args.tool == "dlc" else ""
            hint += "--cm-per-pixel, " if args.tool == "trex" else ""
            print(
                f"warning: {out}: {n_out} of {n_ok} positions lie outside the tank (0-"
                f"{side.tank_length_m:g} x 0-{side.tank_width_m:g} m of the sidecar's "
                f"calibration); check the calibration, {hint}--individual",
                file=sys.stderr,
            )
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(
            f"error: {exc.filename or out}: {exc.strerror or exc}; check the path and permissions",
            file=sys.stderr,
        )
        return 2
    n_ok = int((df["quality"] == QUALITY_OK).sum())
    print(
        f"wrote {out}: {len(df)} frames, {n_ok} ok, {len(df) - n_ok} lost "
        f"({args.tool}: {args.source})"
    )
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
