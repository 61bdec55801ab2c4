"""The disk-cached integrator of the built-in hooks gives the composed hooks' numbers.

The base model runs through :data:`pipeline.model.hook_cache.integrate_base`, every
registered effect through :data:`~pipeline.model.hook_cache.integrate_builtin`; the
generic path
(``SimulationOptions(hooks="generic")``, the kernels chained by ``compose_hooks``) is
the reference it must match bit for bit.  A user's extension with kernels of its own
takes the generic path and still works.
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass

import numba as nb
import numpy as np
import pytest

from pipeline.model import builtin_hooks, hook_cache
from pipeline.model.effects import EFFECTS, make_effect
from pipeline.model.extensions import ModelExtension, SimulationContext, pack_extensions
from pipeline.model.params import FishParams
from pipeline.model.simulate import SimulationOptions, TrialSetting, simulate

SETTING = TrialSetting(joint="JN1", tail_beat_frequency=2.0, xi_deg=40.0, duration=4.0,
                       initial_pose=(0.8, 1.6, 0.0))
GENERIC = SimulationOptions(hooks="generic")
MODEL_EFFECTS = sorted(n for n, c in EFFECTS.items() if c.side == "model")
FIELDS = ("t", "q", "q_dot", "phi", "phi_dot", "torque", "actuator_power", "drag_power",
          "extension_state")


def _context() -> SimulationContext:
    params = FishParams()
    return SimulationContext(
        coefficients=dict(params.hydro.values("identified")), tail_beat_frequency=2.0,
        xi_deg=40.0, stiffness=1.0, fluid_density=params.conventions.fluid_density,
        body=params.body)


def _assert_identical(a, b) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_every_registered_model_effect_takes_the_cached_path():
    for name in MODEL_EFFECTS:
        packed = pack_extensions([make_effect(name, 1.0)], _context())
        assert builtin_hooks.builtin_hook_params(packed) is not None, name


def test_base_model_identical_to_generic_hooks():
    _assert_identical(simulate(SETTING), simulate(SETTING, options=GENERIC))


@pytest.mark.parametrize("name", MODEL_EFFECTS)
def test_effect_identical_to_generic_hooks(name):
    eff = [make_effect(name, 2.0)]
    cached = simulate(SETTING, extensions=eff)
    generic = simulate(SETTING, extensions=eff, options=GENERIC)
    _assert_identical(cached, generic)
    assert np.max(np.abs(cached.q_dot - simulate(SETTING).q_dot)) > 1e-4  # the effect acts


def test_combination_identical_to_generic_hooks():
    """A drive with states and two force kernels: slices and order as the chain's."""
    effs = [make_effect("current_drift", 1.0), make_effect("servo_lag", 1.0),
            make_effect("joint_damping", 3.0)]
    cached = simulate(SETTING, extensions=effs)
    _assert_identical(cached, simulate(SETTING, extensions=effs, options=GENERIC))
    assert cached.extension_state.shape == (cached.t.size, 2)


# ------------------------------------------------------------------ a user's extension


@nb.njit
def _user_damping(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    # the built-in joint damping, written out by a user
    Q[5] -= hp[0] * pd[5] + hp[1] * math.tanh(pd[5] / hp[2])


@nb.njit
def _user_lag(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd):
    # the built-in servo lag for tau > 0, written out by a user
    for i in range(2):
        phi[i] = es[i]
        dphi[i] = (phi_c[i] - es[i]) / hp[0]
        ddphi[i] = (dphi_c[i] - dphi[i]) / hp[0]
        esd[i] = dphi[i]


@dataclass
class UserDamping(ModelExtension):
    name: str = "user_damping"
    force_kernel = _user_damping

    def pack(self, context):
        ref = EFFECTS["joint_damping"]
        return np.array([ref.reference["c_viscous"] * self.size,
                         ref.reference["c_coulomb"] * self.size, ref.reference["epsilon"]])


@dataclass
class UserLag(ModelExtension):
    name: str = "user_lag"
    n_states: int = 2
    drive_kernel = _user_lag

    def pack(self, context):
        return np.array([EFFECTS["servo_lag"].reference["tau_s"] * self.size])


def test_user_extension_takes_the_generic_path_and_matches_the_builtin():
    """A user's kernels are not in the cached integrator; the same maths gives the same
    numbers through the generic path, alone and after a built-in effect."""
    user = [UserDamping(size=2.0), UserLag(size=1.0)]
    assert builtin_hooks.builtin_hook_params(pack_extensions(user, _context())) is None
    builtin = [make_effect("joint_damping", 2.0), make_effect("servo_lag", 1.0)]
    _assert_identical(simulate(SETTING, extensions=user), simulate(SETTING, extensions=builtin))
    mixed = [make_effect("current_drift", 1.0), UserDamping(size=2.0)]
    same = [make_effect("current_drift", 1.0), make_effect("joint_damping", 2.0)]
    _assert_identical(simulate(SETTING, extensions=mixed), simulate(SETTING, extensions=same))


# ------------------------------------------------------------------ the cache key


def test_cache_key_covers_every_file_compiled_in():
    names = {p.name for p in hook_cache.DEPENDENCIES}
    assert {"dynamics.py", "cpg.py", "effects.py", "builtin_hooks.py"} <= names
    for kernel in builtin_hooks.DRIVE_KERNELS + builtin_hooks.FORCE_KERNELS:
        assert kernel.py_func.__code__.co_filename.endswith("effects.py")


def test_source_token_follows_file_contents(tmp_path):
    f = tmp_path / "effects.py"
    f.write_text("a = 1\n")
    first = hook_cache.source_token([f])
    f.write_text("a = 2\n")
    assert hook_cache.source_token([f]) != first
    f.write_text("a = 1\n")
    assert hook_cache.source_token([f]) == first
    for f in (hook_cache.integrate_base, hook_cache.integrate_builtin):
        assert f.py_func.__closure__[0].cell_contents == hook_cache.SOURCE_TOKEN


def test_fresh_process_loads_the_integrator_from_disk():
    """After this process compiled (or loaded) it, a new process compiles nothing."""
    simulate(SETTING)
    simulate(SETTING, extensions=[make_effect(MODEL_EFFECTS[0], 1.0)])
    code = (
        "from pipeline.model import dynamics, hook_cache\n"
        "from pipeline.model.effects import EFFECTS, make_effect\n"
        "from pipeline.model.simulate import TrialSetting, simulate\n"
        "s = TrialSetting(joint='JN1', tail_beat_frequency=2.0, xi_deg=40.0, duration=1.0)\n"
        "simulate(s)\n"
        "for n, c in EFFECTS.items():\n"
        "    if c.side == 'model':\n"
        "        simulate(s, extensions=[make_effect(n, 1.0)])\n"
        "for f in (hook_cache.integrate_base, hook_cache.integrate_builtin):\n"
        "    print(sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values()))\n"
        "print(len(dynamics.integrate_rk4.overloads))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    base_hits, base_misses, hits, misses, rk4_compiled = map(int, out)
    assert (base_hits, base_misses, hits, misses, rk4_compiled) == (1, 0, 1, 0, 0)
