"""Atomic file output and provenance headers shared by every stage.

Every result is written to a temporary file in the destination folder and moved
into place with :func:`os.replace`, so an interrupted or failing stage never
leaves a partial file behind (the guide's "no partial output" rule).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NoReturn

import pandas as pd

from pipeline import __version__


class PipelineError(RuntimeError):
    """An input problem the user can fix; the message is one line naming file and fix."""


def _tmp_in(path: Path) -> tuple[int, str]:
    path.parent.mkdir(parents=True, exist_ok=True)
    # a killed earlier writer of this same target (SIGKILL skips clean-up) leaves its
    # temporary file behind; one writer per target at a time, so it is safe to remove
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        try:
            stale.unlink()
        except OSError:
            pass
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    # mkstemp makes 0600 files; results are meant to be shared like any other file
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    return fd, tmp


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + ``os.replace``).

    Raises
    ------
    OSError
        with ``filename`` set to ``path`` (not the temporary file), so the one-line
        message of :func:`run_main` names the file the user asked for.
    """
    path = Path(path)
    try:
        fd, tmp = _tmp_in(path)
    except OSError as exc:
        raise _naming(exc, path) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise _naming(exc, path) from None
        raise
    return path


def _naming(exc: OSError, path: Path) -> OSError:
    # a failed write() carries no file name; the temporary file's name means nothing
    # to the user: name the destination
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_mapping(path: str | os.PathLike, data: dict) -> Path:
    """Write a mapping as YAML (``.yaml``/``.yml``, keys in order) or JSON, atomically."""
    import yaml

    path = Path(path)
    if path.suffix in (".yaml", ".yml"):
        text = yaml.safe_dump(data, sort_keys=False)
    else:
        text = json.dumps(data, indent=2) + "\n"
    return atomic_write_text(path, text)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically (NaN written as ``null``)."""
    return atomic_write_text(path, json.dumps(_clean(obj), indent=2, allow_nan=False) + "\n")


def _clean(obj: Any) -> Any:
    # JSON has no NaN/inf; numpy scalars are not JSON-serialisable.
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_clean(v) for v in obj.tolist()]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def atomic_write_csv(
    path: str | os.PathLike, frame: pd.DataFrame, provenance: dict[str, Any] | None = None
) -> Path:
    """Write ``frame`` as CSV atomically, with ``# key: value`` provenance lines on top.

    Read it back with ``pandas.read_csv(path, comment="#")``.
    """
    lines = []
    for key, value in (provenance or {}).items():
        lines.append(f"# {key}: {json.dumps(_clean(value))}\n")
    body = frame.to_csv(index=False, float_format="%.9g", lineterminator="\n")
    return atomic_write_text(path, "".join(lines) + body)


def read_csv(path: str | os.PathLike) -> pd.DataFrame:
    """Read a CSV written by :func:`atomic_write_csv` (provenance comments skipped)."""
    return pd.read_csv(path, comment="#")


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (provenance of inputs)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def git_revision() -> str:
    """Current git revision of the source tree, or ``"unknown"`` outside a checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(inputs: Iterable[str | os.PathLike] = (), **parameters: Any) -> dict[str, Any]:
    """Provenance record: package version, git revision, input hashes and parameters."""
    return {
        "package": f"fishpipe {__version__}",
        "git_revision": git_revision(),
        "inputs": {str(p): file_sha256(p) for p in inputs if Path(p).is_file()},
        "parameters": parameters,
    }


# --------------------------------------------------------------------------------------
# Command-line entry: input and environment errors as one line
# --------------------------------------------------------------------------------------

#: errno values of "the disk is full" (EFBIG: a file-size limit such as RLIMIT_FSIZE).
_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
#: errno values of "this place cannot be written".
_READ_ONLY = {errno.EROFS, errno.EACCES, errno.EPERM}


def os_error_line(exc: OSError) -> str:
    """One line for an environment error: the file, what happened, what to do."""
    name = exc.filename if exc.filename is not None else "(file unknown)"
    what = exc.strerror or str(exc)
    if exc.errno in _FULL:
        return (f"{name}: cannot write, disk full ({what}); free space on that disk or "
                "pass RESULTS=<dir> on another one, then rerun")
    if exc.errno in _READ_ONLY:
        return (f"{name}: cannot write ({what}); make the folder writable or pass "
                "RESULTS=<dir> (a writable folder), then rerun")
    if exc.errno == errno.ENOENT:
        return f"{name}: not found ({what}); check the path"
    return f"{name}: {what}; check the file and its folder, then rerun"


def run_main(main: Callable[..., int | None], *args: Any) -> NoReturn:
    """Run a CLI ``main`` and exit with its status; errors as one line on stderr.

    Every ``python -m pipeline...`` entry point ends here, so what the user sees for
    an input or environment problem is the same everywhere: a :class:`PipelineError`
    (exit 2), an :class:`OSError` such as a read-only folder or a full disk, named by
    the file being written (exit 1), Ctrl-C (exit 130, no traceback; every output is
    written atomically, so nothing half-written stays).
    """
    try:
        code = main(*args)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        print("error: interrupted (Ctrl-C); finished files are kept, nothing half-written; "
              "rerun to complete", file=sys.stderr)
        code = 130
    except OSError as exc:
        print(f"error: {os_error_line(exc)}", file=sys.stderr)
        code = 1
    raise SystemExit(int(code or 0))
