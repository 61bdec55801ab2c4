"""Reading the files of TRex, idtracker.ai and DeepLabCut for :mod:`pipeline.vision.importers`.

Each reader turns one tool's file (in any of the layouts its releases write) into plain
arrays and a list of notes; the importers map those to the tracks table.  A reader raises
:class:`~pipeline.io.PipelineError` with one line naming the file, the problem and the fix,
and never lets a parser's traceback through.

Notes are ``(kind, text)`` pairs, ``kind`` ``"warning"`` or ``"note"``: a file cut short
(the last row without its line end, dropped: a cut number is a wrong number), the body
parts chosen by name, and the like.  The CLI prints each as one line on stderr.
"""

from __future__ import annotations

import io
import json
import pickle
import re
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.io import PipelineError

Notes = list[tuple[str, str]]

#: TRex header units (``X#wcentroid (cm)``) -> cm per unit; px has no factor.
_TREX_UNITS_CM = {"cm": 1.0, "mm": 0.1, "m": 100.0}
_TREX_UNIT_RE = re.compile(r"^(?P<name>.*?)\s*\((?P<unit>[^()]*)\)\s*$")


def read_text(path: Path, fix: str) -> tuple[str, Notes]:
    """The file as text (UTF-8, a byte-order mark dropped) and a note when it is cut short.

    A file whose last row has no line end was cut while being written or copied: that row
    is dropped (its last number may be cut too) and a warning says so, with the counts.
    """
    src = str(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise PipelineError(f"{src}: cannot read ({exc.strerror or exc}); {fix}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise PipelineError(f"{src}: not UTF-8 text (a binary file?); {fix}") from None
    notes: Notes = []
    if text and not text.endswith(("\n", "\r")):
        cut = text.rfind("\n")
        if cut < 0:
            raise PipelineError(f"{src}: only a partial first line (the file is cut short); {fix}")
        last = text[cut + 1 :]
        head = text.split("\n", 1)[0]
        notes.append((
            "warning",
            f"{src}: the file is cut short: its last line ({last.count(',') + 1} of "
            f"{head.count(',') + 1} fields) has no line end and is dropped (a cut number is a "
            f"wrong one); the {text.count(chr(10))} lines before it are imported; export the "
            "file again for the rest",
        ))  # fmt: skip
        text = text[: cut + 1]
    return text, notes


def _parse_csv(text: str, src: str, fix: str, **kw) -> pd.DataFrame:
    try:
        return pd.read_csv(io.StringIO(text), **kw)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError, IndexError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PipelineError(f"{src}: malformed CSV ({first}); {fix}") from None


# ======================================================================================
# TRex
# ======================================================================================


def trex_column(name: str) -> tuple[str, str | None]:
    """TRex CSV header -> (field name, unit): ``"X#wcentroid (cm)"`` -> ("X#wcentroid", "cm").

    TRex appends ``" (<unit>)"`` from its ``output_annotations`` setting (X, Y, BORDER_
    DISTANCE in cm, SPEED in cm/s, ...); fields without one keep their name.
    """
    name = str(name).strip()
    m = _TREX_UNIT_RE.match(name)
    if m and m.group("name"):
        return m.group("name").strip(), m.group("unit").strip()
    return name, None


def read_trex(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str | None], Notes]:
    """(arrays by field name, unit by field name, notes) of a TRex ``.npz`` or ``.csv``."""
    src = str(path)
    if not path.is_file():
        raise PipelineError(f"{src}: file not found; give a TRex export (.npz or .csv)")
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {k: np.asarray(npz[k]) for k in npz.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise PipelineError(
                f"{src}: cannot read as .npz ({type(exc).__name__}); export the tracking "
                "data from TRex again (output_format npz)"
            ) from None
        return arrays, {k: None for k in arrays}, []
    fix = "export the tracking data from TRex again (output_format csv)"
    text, notes = read_text(path, fix)
    df = _parse_csv(text, src, fix)
    arrays: dict[str, np.ndarray] = {}
    units: dict[str, str | None] = {}
    for col in df.columns:
        name, unit = trex_column(col)
        if name in arrays:  # TRex may write 'frame' twice (pandas: 'frame.1')
            continue
        arrays[name] = pd.to_numeric(df[col], errors="coerce").to_numpy(float)
        units[name] = unit
    return arrays, units, notes


def trex_to_cm(src: str, key: str, unit: str | None) -> float | None:
    """cm per unit of a TRex position header (None: pixels); an unknown unit is an error."""
    if unit is None or unit.lower() == "cm":
        return 1.0
    if unit.lower() == "px":
        return None
    if unit.lower() in _TREX_UNITS_CM:
        return _TREX_UNITS_CM[unit.lower()]
    raise PipelineError(
        f"{src}: unknown unit {unit!r} in the header of {key}; TRex positions are in cm "
        "(or px): give --units cm or --units px"
    )


# ======================================================================================
# idtracker.ai
# ======================================================================================

#: trajectory files by name, never-interpolated first.
IDT_STEMS = (
    "validated", "with_gaps", "trajectories_validated", "trajectories", "without_gaps",
    "trajectories_wo_gaps",
)  # fmt: skip


def idtracker_file(path: Path) -> Path:
    """The trajectory file a SOURCE names: the file itself, or the best one in a folder.

    Folders: ``session_<name>`` or its ``trajectories`` folder (``<stem>.npy``; CSV exports
    of idtracker.ai <= 4 ``<stem>.trajectories.csv``, 5.0/5.1 ``<stem>/<stem>.trajectories
    .csv``, >= 5.2 ``<stem>_csv/trajectories.csv``), or one of those CSV folders.
    """
    if not path.is_dir():
        return path
    folder = path / "trajectories" if (path / "trajectories").is_dir() else path
    cands = [folder / f"{s}.npy" for s in IDT_STEMS]
    for s in IDT_STEMS:
        cands += [folder / f"{s}.trajectories.csv", folder / s / f"{s}.trajectories.csv",
                  folder / f"{s}_csv" / "trajectories.csv"]  # fmt: skip
    cands += [folder / "trajectories.csv", folder / f"{folder.name}.trajectories.csv"]
    for c in cands:
        if c.is_file():
            return c
    raise PipelineError(
        f"{path}: no idtracker.ai trajectory file (looked for <stem>.npy, "
        "<stem>.trajectories.csv, <stem>/<stem>.trajectories.csv, <stem>_csv/trajectories.csv "
        f"with <stem> one of {', '.join(IDT_STEMS)}); pass the file itself as SOURCE"
    )


def _attributes_fps(csv_path: Path) -> float | None:
    """frames_per_second of the attributes JSON beside an idtracker.ai CSV export.

    ``<stem>.trajectories.csv`` pairs with ``<stem>.attributes.json`` (idtracker.ai <= 5.1),
    ``trajectories.csv`` with ``attributes.json`` (>= 5.2).
    """
    name = csv_path.name
    stem = name[: -len("trajectories.csv")] if name.endswith("trajectories.csv") else ""
    for cand in (csv_path.parent / f"{stem}attributes.json",
                 csv_path.parent / "attributes.json"):  # fmt: skip
        if not cand.is_file():
            continue
        try:
            raw = json.loads(cand.read_text(encoding="utf-8-sig")).get("frames_per_second")
            fps = float(raw) if raw is not None else None
        except (OSError, ValueError, TypeError, AttributeError):
            continue
        if fps is not None and np.isfinite(fps) and fps > 0:
            return fps
    return None


def _idtracker_npy(path: Path) -> tuple[np.ndarray, float | None]:
    src = str(path)
    try:
        obj = np.load(path, allow_pickle=True)
    except (OSError, ValueError, EOFError, pickle.UnpicklingError, AttributeError,
            ImportError, IndexError, TypeError) as exc:  # fmt: skip
        raise PipelineError(
            f"{src}: cannot read as .npy ({type(exc).__name__}; truncated or not an "
            "idtracker.ai file?); give the trajectories file written by idtracker.ai"
        ) from None
    fps_meta = None
    if obj.dtype == object and obj.shape == ():
        obj = obj.item()
    if isinstance(obj, dict):
        if "trajectories" not in obj:
            raise PipelineError(
                f"{src}: dict without key 'trajectories' (keys: "
                f"{', '.join(map(str, list(obj)[:8]))}); give idtracker.ai's trajectories file"
            )
        raw = obj.get("frames_per_second")
        try:
            fps_meta = float(np.ravel(raw)[0]) if raw is not None else None
        except (TypeError, ValueError, IndexError):
            fps_meta = None
        obj = obj["trajectories"]
    try:
        traj = np.asarray(obj, dtype=float)
    except (TypeError, ValueError):
        raise PipelineError(
            f"{src}: 'trajectories' is not numeric; give idtracker.ai's trajectories file"
        ) from None
    if traj.ndim == 2 and traj.shape[1] == 2:
        traj = traj[:, None, :]
    if traj.ndim != 3 or traj.shape[2] != 2:
        raise PipelineError(
            f"{src}: 'trajectories' has shape {traj.shape}, expected (n_frames, "
            "n_animals, 2); give idtracker.ai's trajectories file"
        )
    return traj, fps_meta


def read_idtracker(
    path: Path,
) -> tuple[dict[int, np.ndarray], float | None, np.ndarray | None, Notes]:
    """(positions (n, 2) px by animal number 1, 2, ..., frames_per_second or None, the
    CSV's ``seconds`` or None, notes) of an idtracker.ai ``.npy`` or CSV export.

    CSV headers: ``x1,y1,x2,y2,...`` (idtracker.ai >= 5), ``# x1,y1,...`` (<= 4, numpy's
    ``savetxt`` comment mark), optionally a leading ``seconds`` column.  Animals are
    taken by the number in their column names, so a missing pair shifts no other.
    """
    src = str(path)
    if not path.is_file():
        raise PipelineError(f"{src}: file not found; give idtracker.ai's trajectories .npy/.csv")
    if path.suffix.lower() == ".npy":
        traj, fps_meta = _idtracker_npy(path)
        return {i + 1: traj[:, i] for i in range(traj.shape[1])}, fps_meta, None, []
    fix = "give idtracker.ai's trajectories.csv (idtrackerai_csv SESSION)"
    text, notes = read_text(path, fix)
    df = _parse_csv(text, src, fix)
    cols = {}
    for c in df.columns:
        key = str(c).strip().lstrip("#").strip().lower()
        cols.setdefault(key, c)
    xs = {int(m.group(1)): c for k, c in cols.items() if (m := re.fullmatch(r"x(\d+)", k))}
    pos = {
        i: np.c_[pd.to_numeric(df[c], errors="coerce"),
                 pd.to_numeric(df[cols[f"y{i}"]], errors="coerce")].astype(float)
        for i, c in sorted(xs.items()) if f"y{i}" in cols
    }  # fmt: skip
    if not pos:
        raise PipelineError(
            f"{src}: no x1,y1,... columns (found {', '.join(map(str, df.columns[:8]))}); {fix}"
        )
    seconds = None
    for key in ("seconds", "time", "t"):
        if key in cols:
            seconds = pd.to_numeric(df[cols[key]], errors="coerce").to_numpy(float)
            break
    return pos, _attributes_fps(path), seconds, notes


# ======================================================================================
# DeepLabCut
# ======================================================================================

_DLC_FIX = (
    "give DeepLabCut's <video>DLC_<net>.h5 or .csv (analyze_videos(..., save_as_csv=True))"
)


def _dlc_columns(df: pd.DataFrame, src: str) -> pd.DataFrame:
    """Columns as (individual, bodypart, coord); single-animal files get 'single'."""
    cols = df.columns
    names = [str(n).lower() if n is not None else "" for n in (cols.names or [])]
    if cols.nlevels == 3:
        tuples = [("single", str(bp).strip(), str(c).strip().lower()) for _, bp, c in cols]
    elif cols.nlevels == 4:
        tuples = [(str(i).strip(), str(bp).strip(), str(c).strip().lower())
                  for _, i, bp, c in cols]  # fmt: skip
    else:
        raise PipelineError(
            f"{src}: columns have {cols.nlevels} levels ({', '.join(names) or 'unnamed'}), "
            f"not scorer / [individuals /] bodyparts / coords; {_DLC_FIX}"
        )
    df = df.copy()
    df.columns = pd.MultiIndex.from_tuples(tuples)
    return df


def _read_dlc_h5(path: Path) -> pd.DataFrame:
    src = str(path)
    try:
        import tables  # noqa: F401  (pandas reads HDF5 through PyTables)
    except ImportError:
        raise PipelineError(
            f"{src}: reading DeepLabCut's .h5 needs PyTables, which is not installed; "
            "pip install tables (or pip install 'fishpipe[hdf5]'), or give the CSV "
            "(analyze_videos(..., save_as_csv=True))"
        ) from None
    try:
        with pd.HDFStore(path, mode="r") as store:
            keys = store.keys()
            key = "/df_with_missing" if "/df_with_missing" in keys else None
            if key is None and len(keys) == 1:
                key = keys[0]
            if key is None:
                raise PipelineError(
                    f"{src}: HDF5 file with keys {', '.join(keys) or 'none'}, no "
                    f"'df_with_missing'; {_DLC_FIX}"
                )
            df = store[key]
    except PipelineError:
        raise
    except Exception as exc:  # PyTables raises HDF5ExtError, OSError, ValueError, ...
        raise PipelineError(
            f"{src}: cannot read as HDF5 ({type(exc).__name__}; truncated?); {_DLC_FIX}"
        ) from None
    if not isinstance(df, pd.DataFrame) or not isinstance(df.columns, pd.MultiIndex):
        raise PipelineError(f"{src}: HDF5 table is not DeepLabCut's layout; {_DLC_FIX}")
    return df


def read_dlc(path: Path) -> tuple[pd.DataFrame, Notes]:
    """The DLC table with a (individual, bodypart, coord) column MultiIndex, and notes.

    ``.h5`` (DeepLabCut's default output, key ``df_with_missing``; needs PyTables) or
    ``.csv`` (three header rows ``scorer / bodyparts / coords``, multi-animal four with
    ``individuals``; a UTF-8 byte-order mark is accepted).
    """
    src = str(path)
    if not path.is_file():
        raise PipelineError(f"{src}: file not found; {_DLC_FIX}")
    if path.suffix.lower() in (".h5", ".hdf5", ".hdf"):
        return _dlc_columns(_read_dlc_h5(path), src), []
    text, notes = read_text(path, _DLC_FIX)
    head = [ln.split(",", 1)[0].strip().lower() for ln in text.splitlines()[:4]]
    if head[:3] == ["scorer", "bodyparts", "coords"]:
        rows = [0, 1, 2]
    elif head == ["scorer", "individuals", "bodyparts", "coords"]:
        rows = [0, 1, 2, 3]
    else:
        raise PipelineError(
            f"{src}: not a DeepLabCut CSV (first column of the header rows should read "
            "scorer / bodyparts / coords, or scorer / individuals / bodyparts / coords); "
            f"{_DLC_FIX}"
        )
    df = _parse_csv(text, src, "export it again", header=rows, index_col=0)
    return _dlc_columns(df, src), notes


DLC_NOSE = ("nose", "snout", "head_tip", "headtip", "rostrum", "mouth", "tip_of_head")
DLC_HEAD2 = (
    "head",
    "head_center",
    "headcenter",
    "head_back",
    "neck",
    "gills",
    "gill",
    "eye_midpoint",
    "eyes",
    "joint1",
    "j1",
    "pectoral",
    "spine1",
    "body1",
)
DLC_TAIL = (
    "tail_tip",
    "tailtip",
    "fin_tip",
    "fintip",
    "caudal_fin_tip",
    "caudal_tip",
    "tail_end",
    "tailend",
    "caudal_fin",
    "fin",
    "tail",
)


def pick_part(
    parts: list[str],
    wanted: str | None,
    candidates: Sequence[str],
    role: str,
    src: str,
    *,
    required: bool,
    exclude: Sequence[str] = (),
) -> str | None:
    """The body part for ``role``: ``wanted`` (any case), else the first of ``candidates``
    present and not in ``exclude``; None (or an error when ``required``) if none is."""
    low = {p.lower(): p for p in parts}
    if wanted is not None:
        if wanted in parts:
            return wanted
        if wanted.lower() in low:
            return low[wanted.lower()]
        raise PipelineError(
            f"{src}: body part {wanted!r} ({role}) not in the file (has "
            f"{', '.join(parts)}); fix --{role}"
        )
    for c in candidates:
        if c in low and low[c] not in exclude:
            return low[c]
    if required:
        raise PipelineError(
            f"{src}: no {role} body part found among {', '.join(parts)}; name it with --{role}"
        )
    return None
