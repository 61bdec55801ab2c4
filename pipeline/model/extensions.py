"""Hooks through which effects the base model lacks are added without editing its core.

A :class:`ModelExtension` contributes any of

* a **drive kernel** (numba function, signature of
  :func:`pipeline.model.dynamics.noop_drive_hook`) mapping the CPG command of the active
  joints to their actual motion (servo lag, rate limits);
* a **force kernel** (signature of :func:`pipeline.model.dynamics.noop_force_hook`)
  adding generalized forces on p = [x0, y0, theta0, phi1, phi2, phi3];
* extension **states** integrated with the model (``n_states``, ``initial_state``);
* a **coefficient modifier** (``modify_coefficients``) for effects that change the
  table-4 values themselves;
* an **observation** transform (``observe``) for measurement-side effects such as an
  uncorrected lens distortion, applied to the simulated head track.

Each kernel sees only its own slice of the packed parameter and state vectors; the
kernels of several extensions are chained by :func:`compose_hooks`, which caches the
compiled chain by the extensions' kernel identities for the process.  The built-in
effects' kernels (:mod:`pipeline.model.effects`) take a disk-cached integrator instead
(:mod:`pipeline.model.hook_cache`); any other kernel takes the chain.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numba as nb
import numpy as np

from pipeline.model.dynamics import noop_drive_hook, noop_force_hook


@dataclass
class SimulationContext:
    """What an extension may need to pack its parameters."""

    coefficients: dict[str, float]
    tail_beat_frequency: float
    xi_deg: float
    stiffness: float | None
    fluid_density: float
    body: Any
    seed: int = 0


@dataclass
class ModelExtension:
    """Base class: an effect expressed through the model's hooks.

    Subclasses set ``name`` and override what they need.  ``params`` are physical
    parameters (SI); ``size`` scales the effect (0 reproduces the base model exactly).
    """

    params: dict[str, float] = field(default_factory=dict)
    size: float = 1.0
    name: str = "extension"
    n_states: int = 0

    drive_kernel = None  # numba function or None
    force_kernel = None  # numba function or None

    def pack(self, context: SimulationContext) -> np.ndarray:
        """Parameter vector handed to the kernels."""
        return np.zeros(0)

    def initial_state(self, context: SimulationContext) -> np.ndarray:
        return np.zeros(self.n_states)

    def modify_coefficients(self, coefficients: dict[str, float]) -> dict[str, float]:
        return coefficients

    def observe(self, frame):
        """Measurement-side transform of a simulated track DataFrame (identity)."""
        return frame

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "size": self.size, "params": dict(self.params)}


_CACHE: dict[tuple, tuple] = {}


def _kernel(extension: ModelExtension, name: str) -> Any:
    """The extension's numba kernel as stored, not as bound through the instance.

    A numba dispatcher kept as a class attribute is a descriptor: reading it through an
    instance returns a fresh bound method every time, so keying the cache on it would
    miss (and recompile for ~2 s) on every simulation.  ``inspect.getattr_static``
    returns the dispatcher itself; the cache key holds the object (not its ``id``) so a
    garbage-collected kernel's id can never alias a new one.
    """
    k = inspect.getattr_static(extension, name, None)
    if isinstance(k, staticmethod):
        k = k.__func__
    return k


def _chain_force(f, hp0, hp1, es0, es1, rest):
    @nb.njit
    def chained(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
        f(t, p, pd, r, v, th, thd, J, hp[hp0:hp1], es[es0:es1], Q, esd[es0:es1])
        rest(t, p, pd, r, v, th, thd, J, hp, es, Q, esd)

    return chained


def _offset_drive(f, hp0, hp1, es0, es1):
    @nb.njit
    def drive(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd):
        f(t, phi_c, dphi_c, ddphi_c, hp[hp0:hp1], es[es0:es1], phi, dphi, ddphi, esd[es0:es1])

    return drive


@dataclass
class PackedExtensions:
    """The extensions' kernels, packed parameters and states, with each one's slices.

    ``hp_offsets[i]:hp_offsets[i + 1]`` is extension i's slice of ``hook_params``,
    ``es_offsets[i]:es_offsets[i + 1]`` its slice of the extension states.
    """

    drive_kernels: list[Any]
    force_kernels: list[Any]
    hook_params: np.ndarray
    initial_state: np.ndarray
    hp_offsets: np.ndarray
    es_offsets: np.ndarray


def pack_extensions(
    extensions: Sequence[ModelExtension], context: SimulationContext
) -> PackedExtensions:
    """Pack the extensions' parameters and states and check that they fit together."""
    packs = [np.asarray(e.pack(context), dtype=float).ravel() for e in extensions]
    states = [np.asarray(e.initial_state(context), dtype=float).ravel() for e in extensions]
    for e, s in zip(extensions, states, strict=True):
        if s.size != e.n_states:
            raise ValueError(f"extension {e.name}: initial_state has {s.size} != n_states")
    drive_kernels = [_kernel(e, "drive_kernel") for e in extensions]
    drives = [i for i, k in enumerate(drive_kernels) if k is not None]
    if len(drives) > 1:
        names = [extensions[i].name for i in drives]
        raise ValueError(f"at most one drive extension at a time, got {names}")
    return PackedExtensions(
        drive_kernels=drive_kernels,
        force_kernels=[_kernel(e, "force_kernel") for e in extensions],
        hook_params=np.concatenate(packs) if packs else np.zeros(0),
        initial_state=np.concatenate(states) if states else np.zeros(0),
        hp_offsets=np.cumsum([0] + [p.size for p in packs]),
        es_offsets=np.cumsum([0] + [s.size for s in states]),
    )


def compose_hooks(
    extensions: Sequence[ModelExtension], context: SimulationContext
) -> tuple[Any, Any, np.ndarray, np.ndarray]:
    """Chain the extensions' kernels into one drive and one force hook (any kernels).

    This is the generic path: the chain is a closure numba compiles once per process
    and kernel combination.  :mod:`pipeline.model.hook_cache` runs the built-in
    effects' kernels through a disk-cached integrator instead.

    Returns
    -------
    drive_hook, force_hook, hook_params, extension_initial_state
    """
    packed = pack_extensions(extensions, context)
    hp_off, es_off = packed.hp_offsets, packed.es_offsets
    drive_kernels, force_kernels = packed.drive_kernels, packed.force_kernels
    key = tuple(
        (drive_kernels[i], force_kernels[i], int(hp_off[i]), int(hp_off[i + 1]),
         int(es_off[i]), int(es_off[i + 1]))
        for i in range(len(extensions))
    )
    if key not in _CACHE:
        force = noop_force_hook
        for i in reversed(range(len(extensions))):
            k = force_kernels[i]
            if k is not None:
                force = _chain_force(k, hp_off[i], hp_off[i + 1], es_off[i], es_off[i + 1], force)
        drive = noop_drive_hook
        drives = [i for i, k in enumerate(drive_kernels) if k is not None]
        if drives:
            i = drives[0]
            drive = _offset_drive(
                drive_kernels[i], hp_off[i], hp_off[i + 1], es_off[i], es_off[i + 1]
            )
        _CACHE[key] = (drive, force)
    drive, force = _CACHE[key]
    hp = packed.hook_params
    return drive, force, (hp if hp.size else np.zeros(1)), packed.initial_state
