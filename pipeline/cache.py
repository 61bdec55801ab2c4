"""Content-addressed result cache: redo expensive work only when its inputs changed.

Make decides what to rerun from file times.  Touching a sidecar (or rewriting a states
file with the same numbers) makes every aggregate stage out of date, although nothing it
computes from has changed.  A stage whose work is expensive (the gap diagnosis refits
every candidate on many trials) keys that work on the *content* of its inputs -- the
numbers in the tables, the coefficients, the settings and the code version -- and
stores the result under ``<results>/<stage>/cache/<key>.pkl``.  A rerun on identical
content then loads the result instead of recomputing it; any change of a number, a
setting or the package source gives a new key.

The key deliberately ignores provenance headers and file times: they change on every
run without changing the data.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.io import atomic_write_bytes


def _update(h: Any, obj: Any) -> None:
    """Feed a canonical byte form of ``obj`` into the hash ``h``."""
    if isinstance(obj, pd.DataFrame):
        h.update(b"df")
        _update(h, [str(c) for c in obj.columns])
        for c in obj.columns:
            _update(h, obj[c].to_numpy())
    elif isinstance(obj, np.ndarray):
        h.update(b"nd" + str(obj.dtype).encode() + str(obj.shape).encode())
        if obj.dtype == object:
            _update(h, obj.tolist())
        else:
            h.update(np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, dict):
        h.update(b"{")
        for k in sorted(obj, key=str):
            _update(h, str(k))
            _update(h, obj[k])
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for x in obj:
            _update(h, x)
        h.update(b"]")
    elif isinstance(obj, float):
        h.update(b"f" + np.float64(obj).tobytes())
    elif isinstance(obj, (str, int, bool)) or obj is None:
        h.update(json.dumps(obj).encode())
    elif isinstance(obj, Path):
        h.update(b"p" + str(obj).encode())
    elif hasattr(obj, "model_dump"):  # pydantic models (parameter sets, sidecars)
        _update(h, obj.model_dump())
    elif hasattr(obj, "__dataclass_fields__"):
        _update(h, {k: getattr(obj, k) for k in obj.__dataclass_fields__})
    else:
        raise TypeError(f"cannot hash a {type(obj).__name__} for the result cache")


def content_key(*parts: Any) -> str:
    """SHA-256 hex digest of the canonical content of ``parts``.

    Arrays and DataFrames are hashed by dtype, shape and bytes, dicts by sorted key,
    floats by their exact bits; so equal content gives an equal key across processes.
    """
    h = hashlib.sha256()
    for p in parts:
        _update(h, p)
    return h.hexdigest()


def source_digest(*packages: str) -> str:
    """Digest of the source files of ``packages`` (e.g. ``"pipeline.gap"``).

    Part of a cache key so that a code change invalidates the cached results.
    """
    import importlib

    h = hashlib.sha256()
    for name in packages:
        mod = importlib.import_module(name)
        root = Path(mod.__file__).parent if mod.__file__.endswith("__init__.py") else None
        files = sorted(root.rglob("*.py")) if root else [Path(mod.__file__)]
        for f in files:
            h.update(str(f.relative_to(f.parents[1])).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


class ResultCache:
    """Pickled results in a folder, addressed by :func:`content_key`.

    Parameters
    ----------
    folder : where the entries live (created on first write)
    enabled : False turns the cache into a pass-through (``--no-cache``)
    """

    def __init__(self, folder: str | os.PathLike, *, enabled: bool = True) -> None:
        self.folder = Path(folder)
        self.enabled = enabled
        self.hits = 0
        self.misses = 0

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.pkl"

    def get(self, key: str) -> Any | None:
        """The stored value, or None (absent, disabled, or unreadable: then recomputed)."""
        if not self.enabled:
            return None
        p = self._path(key)
        try:
            with open(p, "rb") as fh:
                return pickle.load(fh)
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError):
            return None

    def put(self, key: str, value: Any) -> None:
        """Store ``value`` atomically (a killed run never leaves a half-written entry)."""
        if self.enabled:
            atomic_write_bytes(self._path(key), pickle.dumps(value, protocol=5))

    def get_or_compute(self, key: str, compute: Callable[[], Any]) -> Any:
        """``get(key)``, else ``compute()`` stored under ``key``."""
        value = self.get(key)
        if value is not None:
            self.hits += 1
            return value
        self.misses += 1
        value = compute()
        self.put(key, value)
        return value
