"""Disk-cached integrators for the base model and the built-in effects.

:func:`pipeline.model.dynamics.integrate_rk4` takes its effect hooks as numba
dispatchers, so numba compiles it anew in every process for every hook combination
(~10 s each) and cannot cache it on disk.  Two ``cache=True`` functions call the same
``integrate_rk4`` with fixed hooks instead: :data:`integrate_base` with the noop hooks
(the base model) and :data:`integrate_builtin` with the two hooks of
:mod:`pipeline.model.builtin_hooks` (the effects registered in
:mod:`pipeline.model.effects`, alone or combined).  A process that finds the cache
compiles nothing for them; any other kernel (a user's
:class:`~pipeline.model.extensions.ModelExtension`) takes the generic path,
:func:`~pipeline.model.extensions.compose_hooks`.

The hooks are named as attributes of their module (``builtin_hooks.drive_hook``): a
dispatcher named as a plain global is passed to ``integrate_rk4`` as the address of a
Python object, which numba refuses to cache ("uses dynamic globals").

Stale code: numba checks a cached function against its own source file only, not
against the files of the functions compiled into it.  Each cached integrator is
therefore a closure over :data:`SOURCE_TOKEN`, a hash of every source file whose numba
functions it reaches (:data:`DEPENDENCIES`, found by walking the dispatchers' globals);
numba keys its cache on the closure variables' values, so an edit to ``effects.py``,
``builtin_hooks.py``, ``dynamics.py`` or ``cpg.py`` selects a fresh compile.
"""

from __future__ import annotations

import hashlib
import types
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numba as nb
from numba.core.dispatcher import Dispatcher

from pipeline.model import builtin_hooks, dynamics
from pipeline.model.dynamics import integrate_rk4


def _referenced(func: Any) -> Iterable[Any]:
    """Objects a Python function's code names through its globals and closure."""
    codes = [func.__code__]
    names: set[str] = set()
    while codes:
        code = codes.pop()
        names.update(code.co_names)
        codes.extend(c for c in code.co_consts if isinstance(c, types.CodeType))
    for name in names:
        obj = func.__globals__.get(name)
        if isinstance(obj, types.ModuleType):  # module.attribute access
            yield from (getattr(obj, n) for n in names if hasattr(obj, n))
        elif obj is not None:
            yield obj
    for cell in func.__closure__ or ():
        yield cell.cell_contents


def dependency_files(roots: Iterable[Any]) -> list[Path]:
    """Source files of every numba function the ``roots`` dispatchers reach."""
    files: set[Path] = set()
    seen: set[int] = set()
    stack = list(roots)
    while stack:
        disp = stack.pop()
        if id(disp) in seen:
            continue
        seen.add(id(disp))
        files.add(Path(disp.py_func.__code__.co_filename).resolve())
        stack.extend(o for o in _referenced(disp.py_func) if isinstance(o, Dispatcher))
    return sorted(files)


def source_token(files: Iterable[Path]) -> int:
    """A 60-bit hash of the files' names and contents (a missing file: its name)."""
    h = hashlib.sha256()
    for f in map(Path, files):
        h.update(f.name.encode())
        if f.is_file():
            h.update(f.read_bytes())
    return int(h.hexdigest()[:15], 16)


#: source files compiled into :func:`integrate_builtin` (its cache depends on them)
DEPENDENCIES = dependency_files([integrate_rk4, builtin_hooks.drive_hook,
                                 builtin_hooks.force_hook])
#: hash of :data:`DEPENDENCIES`: part of the cached integrator's cache key
SOURCE_TOKEN = source_token(DEPENDENCIES + [Path(__file__).resolve()])


def _cached_integrators(token: int):
    """``integrate_rk4`` on the built-in hooks and on the noop hooks, cached under ``token``."""

    @nb.njit(cache=True)
    def integrate_builtin(y0, t0, dt_out, n_out, substeps, phys, cpg_prm, hp, v_limit):
        _ = token  # a closure variable: numba's cache key includes its value
        return integrate_rk4(y0, t0, dt_out, n_out, substeps, phys, cpg_prm, hp,
                             builtin_hooks.drive_hook, builtin_hooks.force_hook, v_limit)

    @nb.njit(cache=True)
    def integrate_base(y0, t0, dt_out, n_out, substeps, phys, cpg_prm, hp, v_limit):
        _ = token
        return integrate_rk4(y0, t0, dt_out, n_out, substeps, phys, cpg_prm, hp,
                             dynamics.noop_drive_hook, dynamics.noop_force_hook, v_limit)

    return integrate_builtin, integrate_base


#: ``integrate_rk4(y0, t0, dt_out, n_out, substeps, phys, cpg_prm, hp, v_limit)`` with the
#: built-in hooks (``hp`` from :func:`.builtin_hooks.builtin_hook_params`), and the same
#: with the noop hooks: the base model, whose trivial hooks numba then inlines (through
#: the built-in hooks it runs ~10 % slower)
integrate_builtin, integrate_base = _cached_integrators(SOURCE_TOKEN)
