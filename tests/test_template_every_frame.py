"""``recovery.refine_every_ok``: every ok frame takes its accepted head-template fit.

One short colour-on-blue clip (the look whose codec-moved chroma edges the head window
amplifies), tracked with the option on and off; a small template (20 frames) so that it
is built while tracking and the later frames are fitted as they arrive.  The chain fit is
off (it does not read the head pose the option changes) to keep the test cheap.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_vision import Clip

from pipeline.vision import VisionOptions, track_video


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    clip = Clip("colour_on_blue", seconds=4.0, seed=11, start=(1.3, 2.2), heading_deg=20.0)
    video = clip.write(tmp_path_factory.mktemp("every_ok"), "blue")
    base = VisionOptions().with_changes(
        recovery={"template_frames": 20, "calib_frames": 10}, body_fit={"enabled": False})
    out = {}
    for on in (True, False):
        opts = base.with_changes(recovery={"refine_every_ok": on})
        out[on] = track_video(video, video.with_suffix(".json"), options=opts)
    return clip, out


def test_ok_frames_take_the_accepted_template_pose(runs):
    _, res = runs
    on, off = res[True].tracks, res[False].tracks
    g_on, g_off = res[True].summary["glare_recovery"], res[False].summary["glare_recovery"]
    ok = (on.quality == "ok").to_numpy()
    # the option flags nothing: the same frames are ok either way
    assert (on.quality == off.quality).all()
    every = (on.pose_fit == 2).to_numpy() & (off.pose_fit == 0).to_numpy()
    assert every.sum() == g_on["refined_every_ok"] > 0.5 * ok.sum(), g_on
    assert g_on["every_ok_fitted"] >= g_on["refined_every_ok"]
    # on: those frames' pose is their fit's; off: the head window's, and not fitted
    np.testing.assert_allclose(on.x0[every], on.fit_x0[every], atol=1e-12)
    np.testing.assert_allclose(on.y0[every], on.fit_y0[every], atol=1e-12)
    assert off.fit_x0[every].isna().all()
    assert g_off.get("refined_every_ok", 0) == 0
    assert (off.pose_fit == 2).sum() == g_off.get("refined", 0)
    # most fits lie within refine_every_ok_mm of the window's pose; one beyond it is taken
    # too (refined_beyond_tol) unless the whole-body chain sides with the window -- the
    # chain fit is off here, so none is kept by it
    d = np.hypot(on.x0 - off.x0, on.y0 - off.y0).to_numpy()[every]
    tol = VisionOptions().recovery.refine_every_ok_mm * 1e-3
    assert 0.0 < np.median(d) < tol
    assert g_on["kept_by_chain"] == 0
    # a CM more than 1.5 tol off (the window centroid's tol plus the head-link CM's lever
    # arm on the headings' difference) is a fit beyond the tolerance, and counted as one
    assert 0 < (d > 1.5 * tol).sum() <= g_on["refined_beyond_tol"], g_on
