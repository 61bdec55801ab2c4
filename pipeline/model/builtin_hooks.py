"""The built-in effects' kernels behind two fixed hooks, chosen by a header of ids.

:func:`drive_hook` and :func:`force_hook` (signatures of
:func:`pipeline.model.dynamics.noop_drive_hook` and ``noop_force_hook``) read which
kernels of :mod:`pipeline.model.effects` to run, and each one's slices of the parameter
and state vectors, from a header in front of the hook parameters
(:func:`builtin_hook_params`), and call the kernels by an if/elif on their id.  So one
compiled integrator serves every built-in effect and any combination of them
(:mod:`pipeline.model.hook_cache` caches it on disk; the base model has its own there,
on the noop hooks, which numba inlines).

Header of the hook parameters (floats holding small integers; offsets into the whole
vector)::

    [drive_id, hp0, hp1, es0, es1, n_force, (force_id, hp0, hp1, es0, es1) * n_force, ...]

``drive_id`` 0 is the identity drive; id k >= 1 is ``DRIVE_KERNELS[k - 1]`` (and
``FORCE_KERNELS[k - 1]``).  Force kernels run in the extensions' order, as the chain of
:func:`pipeline.model.extensions.compose_hooks` runs them.  A new built-in kernel is one
entry in the tuple and one branch in the hook (``tests/test_model_hook_cache.py``
checks that every registered effect's kernels are here and give the chain's numbers).

The hooks are ``cache=False``: they are compiled only into the cached integrator, whose
cache key covers this file and the kernels' (a cached hook would be checked against
this file's timestamp alone and could keep stale kernel code).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from pipeline.model.dynamics import noop_drive_hook
from pipeline.model.effects import (
    _current_force,
    _joint_damping_force,
    _reactive_force,
    _reynolds_force,
    _servo_lag_drive,
    _wave_force,
)
from pipeline.model.extensions import PackedExtensions

#: built-in drive kernels; id k is entry k - 1 (0: the identity drive)
DRIVE_KERNELS = (_servo_lag_drive,)
#: built-in force kernels; id k is entry k - 1
FORCE_KERNELS = (_joint_damping_force, _reynolds_force, _reactive_force, _wave_force,
                 _current_force)
#: header length before the force entries
HEADER_DRIVE = 6
#: numbers per force entry of the header
HEADER_FORCE = 5


@nb.njit(cache=False)  # compiled into the cached integrator only
def drive_hook(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd):
    """The drive kernel the header names, on its slices (0: identity drive)."""
    kid = int(hp[0])
    if kid == 0:
        noop_drive_hook(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd)
        return
    a, b, c, d = int(hp[1]), int(hp[2]), int(hp[3]), int(hp[4])
    if kid == 1:
        _servo_lag_drive(t, phi_c, dphi_c, ddphi_c, hp[a:b], es[c:d], phi, dphi, ddphi,
                         esd[c:d])


@nb.njit(cache=False)  # compiled into the cached integrator only
def force_hook(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    """The force kernels the header names, in order, each on its slices."""
    for j in range(int(hp[5])):
        o = HEADER_DRIVE + HEADER_FORCE * j
        kid = int(hp[o])
        a, b, c, d = int(hp[o + 1]), int(hp[o + 2]), int(hp[o + 3]), int(hp[o + 4])
        h = hp[a:b]
        e = es[c:d]
        ed = esd[c:d]
        if kid == 1:
            _joint_damping_force(t, p, pd, r, v, th, thd, J, h, e, Q, ed)
        elif kid == 2:
            _reynolds_force(t, p, pd, r, v, th, thd, J, h, e, Q, ed)
        elif kid == 3:
            _reactive_force(t, p, pd, r, v, th, thd, J, h, e, Q, ed)
        elif kid == 4:
            _wave_force(t, p, pd, r, v, th, thd, J, h, e, Q, ed)
        elif kid == 5:
            _current_force(t, p, pd, r, v, th, thd, J, h, e, Q, ed)


def builtin_hook_params(packed: PackedExtensions) -> np.ndarray | None:
    """Hook parameters with the header :func:`integrate_builtin` reads.

    None when an extension has a kernel that is not built in (it takes the generic
    path, :func:`~pipeline.model.extensions.compose_hooks`).
    """
    drive_ids = {k: i + 1 for i, k in enumerate(DRIVE_KERNELS)}
    force_ids = {k: i + 1 for i, k in enumerate(FORCE_KERNELS)}
    kernels = zip(packed.drive_kernels, packed.force_kernels, strict=True)
    if any((d is not None and d not in drive_ids) or (f is not None and f not in force_ids)
           for d, f in kernels):
        return None
    forces = [i for i, k in enumerate(packed.force_kernels) if k is not None]
    n_head = HEADER_DRIVE + HEADER_FORCE * len(forces)
    hp_off = packed.hp_offsets + n_head
    es_off = packed.es_offsets
    head = np.zeros(n_head)
    drives = [i for i, k in enumerate(packed.drive_kernels) if k is not None]
    if drives:
        i = drives[0]
        head[0:5] = (drive_ids[packed.drive_kernels[i]], hp_off[i], hp_off[i + 1],
                     es_off[i], es_off[i + 1])
    head[5] = len(forces)
    for j, i in enumerate(forces):
        o = HEADER_DRIVE + HEADER_FORCE * j
        head[o:o + HEADER_FORCE] = (force_ids[packed.force_kernels[i]], hp_off[i],
                                    hp_off[i + 1], es_off[i], es_off[i + 1])
    return np.concatenate([head, packed.hook_params])
