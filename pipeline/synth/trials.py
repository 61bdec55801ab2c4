"""Trial design and simulation of the virtual tank: what each synthetic experiment is.

A trial is one straight swim from rest: the fish starts near one end of the
5 m x 4 m tank, heading along the long side with a small random offset, and the trial
ends when any point of the fish comes within ``wall_margin_m`` (0.3 m) of a wall or after
``max_duration_s`` (20 s).  The tail-beat frequency is the robot's omega times the
documented ratio, with a small per-trial scatter as real robots have.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.model.effects import Effect, make_effect
from pipeline.model.params import FishParams
from pipeline.model.simulate import TrialSetting, simulate

DEFAULT_OMEGAS = (18, 20, 22, 24, 26, 28)
DEFAULT_JOINTS = ("JN1", "JN2", "JN3", "JN4")
DEFAULT_XIS = (10.0, 70.0)


@dataclass(frozen=True)
class EffectSpec:
    """An injected effect: contract name, size and optional explicit parameters."""

    name: str
    size: float = 1.0
    params: dict[str, float] = field(default_factory=dict)

    def build(self) -> Effect:
        return make_effect(self.name, self.size, **self.params)


@dataclass(frozen=True)
class TrialSpec:
    """Everything that defines one synthetic trial (deterministic given ``seed``)."""

    trial_id: str
    joint: str
    omega: float
    xi_deg: float
    seed: int
    frequency_scatter: float = 0.015
    effects: tuple[EffectSpec, ...] = ()
    look: str = "dark_on_light"
    role: str | None = None
    #: seed of the tank scene (textures, lights, caustic fields): the trials of one
    #: recording session share it, as one lab films one build in one tank set-up (and
    #: the renderer builds it once per process); None = a scene of the trial's own.
    scene_seed: int | None = None

    def rng(self, stream: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, stream])

    def lab_clock_s(self) -> float:
        """Lab-clock time (s) at the trial's start: phases the shared tank's caustics."""
        return float(self.rng(3).uniform(0.0, 3600.0))

    def tail_beat_frequency(self, params: FishParams) -> float:
        """Measured f: omega x ratio x (1 + N(0, scatter))."""
        scatter = self.rng(1).normal(0.0, self.frequency_scatter)
        return params.tail_beat_frequency(self.omega) * (1.0 + scatter)

    def start_pose(self, tank_size_m: Sequence[float], body_length: float) -> tuple[float, ...]:
        """(x0, y0, theta0): near the x = 0 end, mid-width, heading +x +- a few degrees."""
        rng = self.rng(2)
        L, W = tank_size_m
        x = 0.35 + 0.6 * body_length + rng.uniform(0.0, 0.15)  # nose ~0.6 m from the wall
        y = W / 2 + rng.uniform(-0.35, 0.35)
        theta = math.radians(rng.uniform(-3.0, 3.0))
        return (x, y, theta)


def session_seed(seed: int, joint: str) -> int:
    """Scene seed of a recording session: one per folder seed and robot build.

    Each build is filmed in its own session (the lights and the tank's floor differ a
    little from day to day), so a default folder holds 4 tanks per look, not 48.
    """
    return int(seed) * 100003 + 7919 * (1 + sum(map(ord, joint)))


def trial_id(joint: str, omega: float, xi_deg: float, suffix: str = "") -> str:
    """Readable, file-safe id such as ``JN1_w28_xi70``."""
    return f"{joint}_w{omega:g}_xi{xi_deg:g}{suffix}".replace(".", "p")


def default_trials(
    *,
    joints: Iterable[str] = DEFAULT_JOINTS,
    omegas: Iterable[float] = DEFAULT_OMEGAS,
    xis: Iterable[float] = DEFAULT_XIS,
    seed: int = 0,
    effects: Sequence[EffectSpec] = (),
    look: str = "alternate",
) -> list[TrialSpec]:
    """The default set: JN1-JN4 x omega 18..28 x xi (10, 70 by default) = 48 trials.

    ``look="alternate"`` gives the dark robot on a light floor to even-numbered trials
    and the coloured robot on a blue floor to odd ones, so both looks are exercised.
    The trials of one build share a scene (:func:`session_seed`), in the order the
    trials are listed: build by build, omega ascending within each xi.
    """
    specs = []
    i = 0
    for joint in joints:
        for xi in xis:
            for omega in omegas:
                if look == "alternate":
                    lk = "dark_on_light" if i % 2 == 0 else "colour_on_blue"
                else:
                    lk = look
                specs.append(TrialSpec(
                    trial_id=trial_id(joint, omega, xi), joint=joint, omega=float(omega),
                    xi_deg=float(xi), seed=seed * 100003 + i, effects=tuple(effects), look=lk,
                    scene_seed=session_seed(seed, joint),
                ))
                i += 1
    return specs


def quick_trials(*, seed: int = 0, effects: Sequence[EffectSpec] = ()) -> list[TrialSpec]:
    """Three trials for tests: the identification trial and two validation ones."""
    picks = [("JN1", 28, 70.0), ("JN1", 22, 10.0), ("JN4", 24, 70.0)]
    return [
        TrialSpec(trial_id=trial_id(j, w, x), joint=j, omega=float(w), xi_deg=x,
                  seed=seed * 100003 + k, effects=tuple(effects),
                  look="dark_on_light" if k % 2 == 0 else "colour_on_blue",
                  scene_seed=session_seed(seed, j))
        for k, (j, w, x) in enumerate(picks)
    ]


def simulate_trial(
    spec: TrialSpec,
    params: FishParams | None = None,
    *,
    tank_size_m: Sequence[float] = DEFAULT_TANK_SIZE_M,
    max_duration_s: float = 20.0,
    wall_margin_m: float = 0.3,
    dt: float = 1.0 / 240.0,
    extra_effects: Sequence[Effect] = (),
) -> tuple[pd.DataFrame, dict]:
    """Simulate a trial densely (``dt``) and cut it where the fish nears a wall.

    Returns
    -------
    truth : DataFrame
        the contract's truth columns (t, x0, y0, theta0, phi1..3, vx, vy, f_tail) and
        the fin tip xt, yt, sampled every ``dt`` (the renderer integrates sub-frames).
    info : dict
        tail_beat_frequency, the effects' parameters, end reason.
    """
    params = params or FishParams()
    f = spec.tail_beat_frequency(params)
    pose = spec.start_pose(tank_size_m, params.body.body_length)
    effects = [e.build() for e in spec.effects] + list(extra_effects)
    model_effects = [e for e in effects if e.name != "camera_distortion"]
    setting = TrialSetting(joint=spec.joint, tail_beat_frequency=f, xi_deg=spec.xi_deg,
                           duration=max_duration_s, dt=dt, initial_pose=pose, seed=spec.seed)
    res = simulate(setting, params, extensions=model_effects)
    if res.diverged:
        raise RuntimeError(f"{spec.trial_id}: simulation diverged at t={res.t[-1]:.2f} s")
    pts = res.link_points()
    L, W = tank_size_m
    body = np.concatenate([pts["nose"][:, None], pts["joints"], pts["tip"][:, None]], axis=1)
    dist = np.minimum.reduce([body[..., 0], L - body[..., 0], body[..., 1], W - body[..., 1]])
    near = np.nonzero(dist.min(axis=1) < wall_margin_m)[0]
    end = int(near[0]) if near.size else res.t.size
    reason = "wall" if near.size else "max_duration"
    df = res.to_pandas().iloc[:end].copy()
    df["xt"] = pts["tip"][:end, 0]
    df["yt"] = pts["tip"][:end, 1]
    info = {
        "tail_beat_frequency": f,
        "start_pose": pose,
        "end_reason": reason,
        "duration_s": float(df.t.iloc[-1]) if len(df) else 0.0,
        "effects": {e.name: e.describe() for e in effects},
    }
    return df, info


TRUTH_OUTPUT_COLUMNS = ["t", "x0", "y0", "theta0", "phi1", "phi2", "phi3", "vx", "vy", "f_tail",
                        "xt", "yt", "omega0", "tau1", "tau2"]


def truth_at_frames(dense: pd.DataFrame, fps: float) -> pd.DataFrame:
    """Truth at the frame timestamps k / fps (each frame's exposure is centred on its timestamp)."""
    n = int(math.floor(dense.t.iloc[-1] * fps + 1e-9)) + 1
    t = np.arange(n) / fps
    out = {"t": t}
    for c in TRUTH_OUTPUT_COLUMNS[1:]:
        out[c] = np.interp(t, dense.t.to_numpy(), dense[c].to_numpy())
    return pd.DataFrame(out)
