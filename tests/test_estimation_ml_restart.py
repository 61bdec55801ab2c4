"""The maximum-likelihood noise fits restart a search that stalls away from an optimum.

L-BFGS-B stops when one iteration lowers the objective by less than ``ftol`` relative;
on an objective with a large offset (a NLL per frame of about -25) a stalled line
search meets that with the gradient still far from zero.  One track frame moved by 2 mm
(unseen tank seed 2, JN1_w20_xi10) stopped the position fit there: q_jerk 0.0009 ->
0.0026, Vx error 1.75 -> 4.49 mm/s after the first 3 s
(docs/decisions/estimation-ml-restart.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.estimation import ml_noise
from pipeline.estimation.position_model import Drive, heading_axis
from pipeline.estimation.position_noise import fit_position_noise, position_nll
from pipeline.estimation.synthetic import synthetic_trial
from pipeline.estimation.tail_beat import estimate_tail_beat
from pipeline.estimation.tail_signal import lateral_displacement

BOUNDS = [(-5.0, 5.0)] * 2


def _valley(x: np.ndarray) -> float:
    """A curved valley (Rosenbrock's, minimum 0 at (1, 1)) on a large offset."""
    return -1000.0 + 0.1 * ((1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2)


def _fit(x0: list[float]) -> ml_noise.MLFit:
    ok = np.ones(5, bool)
    return ml_noise.maximise_likelihood(lambda use: _valley, lambda theta: np.zeros(5, bool),
                                        np.array(x0), ok, BOUNDS)


@pytest.mark.parametrize("x0", [[-1.5, 2.0], [2.0, -1.0]])
def test_a_stalled_search_is_restarted_to_the_valley_floor(x0, monkeypatch):
    fit = _fit(x0)
    assert _valley(fit.theta) + 1000.0 < 0.005
    # the same search without restarts stops on the valley's wall
    monkeypatch.setattr(ml_noise, "MAX_RESTARTS", 0)
    stalled = _fit(x0)
    assert _valley(stalled.theta) + 1000.0 > 0.1


def test_perturbed_starts_reach_the_same_optimum():
    ends = [_valley(_fit(x0).theta) for x0 in ([-1.5, 2.0], [-1.2, 1.0], [2.0, -1.0])]
    assert max(ends) - min(ends) < 0.005


def test_projected_gradient_ignores_components_pushing_on_a_bound():
    class Res:
        x = np.array([-5.0, 0.0, 5.0])
        jac = np.array([0.3, 1e-4, -0.2])

    assert ml_noise.projected_gradient(Res(), [(-5.0, 5.0)] * 3) == pytest.approx(1e-4)
    Res.jac = np.array([-0.3, 1e-4, 0.2])  # pointing into the box: they count
    assert ml_noise.projected_gradient(Res(), [(-5.0, 5.0)] * 3) == pytest.approx(0.3)


def test_position_noise_fit_ends_at_a_stationary_point():
    trial = synthetic_trial(duration=12.0, seed=3, noise_body_m=(6e-4, 1.7e-4), speed=0.15,
                            f_tail=1.6, vy_amp=0.09)
    tk = trial.tracks
    t = tk["t"].to_numpy()
    z = tk[["x0", "y0"]].to_numpy()
    ok = np.isfinite(z).all(axis=1)
    lat = lateral_displacement(tk["x0"], tk["y0"], tk["theta0"], tk["xt"], tk["yt"])
    tail = estimate_tail_beat(t, lat, ok & np.isfinite(lat), commanded_frequency=1.6)
    drive = Drive.from_tail(t, tail.f, None, tail.gain)
    dt = np.r_[0.0, np.diff(t)]
    angle = heading_axis(tk["theta0"].to_numpy(), ok)
    noise = fit_position_noise(z, ok, dt, drive, n_harm=2, frame_angle=angle)
    use = ok & ~noise.rejected
    zf = np.stack([np.cos(angle) * z[:, 0] + np.sin(angle) * z[:, 1],
                   -np.sin(angle) * z[:, 0] + np.cos(angle) * z[:, 1]], -1)
    theta = np.log([*noise.r, noise.q_jerk, *noise.q_harmonic])

    def per_frame(th: np.ndarray) -> float:
        p = np.exp(th)
        val, _, _ = position_nll(zf, use, dt, drive, p[:2], p[2], p[3:], gate=np.inf)
        return val / len(z)

    h = 1e-4
    grad = np.array([(per_frame(theta + h * e) - per_frame(theta - h * e)) / (2 * h)
                     for e in np.eye(len(theta))])
    free = np.array([name not in noise.at_bound for name in
                     ("r_along", "r_lateral", "q_jerk", "q_harmonic1", "q_harmonic2")])
    assert np.max(np.abs(grad[free])) < ml_noise.RESTART_GTOL
