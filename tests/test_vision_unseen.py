"""Tanks the tracker was not tuned on: a dark floor line beside a dark robot's head.

In one clean folder of the gap bench's video route (a tank of its own, the dark robot on
a light floor with a blue tile grid), the head window -- placed by the outline's own
pixels -- ran 3-5 mm ahead of the head where a grid line lay along the flank or just
ahead of the nose, every such frame ``ok``: the head template's fit, well-determined and
near the truth, landed over ``recovery.refine_every_ok_mm`` from the window and was
dropped, so the wrong window pose stayed (the trial's Vx error 6.8 mm/s RMS, against 2-3
for its neighbours).  Such a fit is now taken unless the frame's whole-body chain sides
with the window (:func:`pipeline.vision.recovery.chain_referee`).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.io import read_csv
from pipeline.synth.generate import RenderSettings, make_folder
from pipeline.synth.trials import TrialSpec
from pipeline.vision import track_video
from pipeline.vision.body_fit import ChainFit
from pipeline.vision.recovery import chain_referee
from pipeline.vision.template import HeadFit

#: window centroid -> head-link CM along the axis (m): the trials' typical value
OFF = -0.036
TOL = 2e-3


def _fit(cx: float, cy: float, theta: float = 0.3) -> HeadFit:
    return HeadFit(cx=cx, cy=cy, ux=math.cos(theta), uy=math.sin(theta), resid=0.05,
                   std_m=1e-4, std_rad=1e-3, cover=0.95, n_px=400, success=True)


def _frame(cx: float, cy: float, chain_cm: tuple[float, float] | None, theta: float = 0.3):
    """A measured frame (the head window's pose) with its fitted chain's head-link CM."""
    chain = None
    if chain_cm is not None:
        pose = np.array([chain_cm[0], chain_cm[1], theta, 0.0, 0.0, 0.0, 1.0])
        chain = ChainFit(pose=pose, std=np.zeros(7), resid=0.05, n_px=900, iterations=4)
    return SimpleNamespace(cx=cx, cy=cy, ux=math.cos(theta), uy=math.sin(theta), chain=chain)


def _cm(cx: float, cy: float, theta: float = 0.3) -> tuple[float, float]:
    return cx + OFF * math.cos(theta), cy + OFF * math.sin(theta)


def _along(d: float, th: float, x: float = 2.0, y: float = 1.5) -> tuple[float, float]:
    """The point ``d`` metres along the body axis from (x, y)."""
    return x + d * math.cos(th), y + d * math.sin(th)


#: the scene of the referee tests: heading TH, the template fit at (2, 1.5), the head
#: window 4 mm ahead of it along the axis (where a floor line drags it)
TH = 0.3
WIN = _along(0.004, TH)


def _verdict(chain) -> str:
    """The referee's verdict on that fit against that window, given the chain's CM."""
    return chain_referee(_fit(2.0, 1.5, TH), _frame(*WIN, chain, TH), OFF, TOL)


def test_the_chain_confirms_the_fit_against_a_window_run_ahead():
    # the chain 0.5 mm from the fit
    assert _verdict(_cm(*_along(-0.0005, TH), TH)) == "fit"
    # the same chain beside the window instead: the window stands
    assert _verdict(_cm(WIN[0] + 0.0003, WIN[1], TH)) == "window"


def test_no_verdict_without_a_chain_near_either():
    assert _verdict(_cm(*_along(-0.008, TH), TH)) == ""
    assert _verdict(None) == ""
    assert _verdict((math.nan, math.nan)) == ""
    # beside the middle of the two, 2.5 mm from each: no verdict
    mid = _cm(2.0 + 0.002 * math.cos(TH) - 0.0015 * math.sin(TH),
              1.5 + 0.002 * math.sin(TH) + 0.0015 * math.cos(TH), TH)
    assert _verdict(mid) == ""


@pytest.fixture(scope="module")
def grid_line_trial(tmp_path_factory):
    """The gap bench's clean trial JN4_w26_xi10 (trial seed 67392, a tank of its own),
    its first 6 s: a grid line lies just ahead of the nose at 2.3-2.4 s and along the
    flank at 5.4-6 s."""
    spec = TrialSpec(trial_id="JN4_w26_xi10", joint="JN4", omega=26.0, xi_deg=10.0,
                     seed=67392, look="dark_on_light")
    folder = tmp_path_factory.mktemp("grid_line")
    make_folder([spec], folder, settings=RenderSettings(), workers=1, progress=False,
                max_duration_s=6.0)  # fmt: skip
    video = folder / "JN4_w26_xi10.mp4"
    res = track_video(video, video.with_suffix(".json"))
    truth = read_csv(folder / "truth" / "JN4_w26_xi10.csv")
    return res, truth


def test_grid_line_frames_are_measured_right_or_flagged(grid_line_trial):
    res, truth = grid_line_trial
    tk = res.tracks
    n = min(len(tk), len(truth))
    tk, tr = tk.iloc[:n], truth.iloc[:n]
    ok = (tk.quality == "ok").to_numpy()
    err = np.hypot(tk.x0 - tr.x0, tk.y0 - tr.y0).to_numpy()
    assert ok.mean() > 0.97
    # no ok frame is left 3 mm off (15 were, up to 17 mm, before the chain refereed)
    assert np.nanmax(err[ok]) < 3e-3, np.nanmax(err[ok])
    rec = res.summary["glare_recovery"]
    assert rec["refined_beyond_tol"] > 0
