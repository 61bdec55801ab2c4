"""pipeline.vision.overlay: the command line draws a tracks table on its video."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pandas as pd

from pipeline.vision.overlay import contact_sheet, main


def test_module_help_prints_usage():
    # `python -m pipeline.vision.overlay --help` once printed nothing (no entry point)
    run = subprocess.run([sys.executable, "-m", "pipeline.vision.overlay", "--help"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode == 0 and run.stdout.startswith("usage: python -m pipeline.vision.overlay")


def _clip_and_tracks(tmp_path, n=6):
    """A clip of a dark dot moving right at 1 mm/px and its tracks (in metres)."""
    w, h = 320, 240
    vw = cv2.VideoWriter(str(tmp_path / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0,
                         (w, h))  # fmt: skip
    u = 60 + 30 * np.arange(n)
    for k in range(n):
        img = np.full((h, w, 3), 200, np.uint8)
        cv2.circle(img, (int(u[k]), 120), 8, (30, 30, 30), -1)
        vw.write(img)
    vw.release()
    side = {"trial_id": "clip", "joint": "JN1", "ks_gmm_per_deg": 100, "omega": 28,
            "xi_deg": 70, "tank_size_m": [0.32, 0.24],
            "calibration": {"homography": [[1e-3, 0, 0], [0, -1e-3, 0.24], [0, 0, 1]]}}
    (tmp_path / "clip.json").write_text(json.dumps(side))
    q = ["ok"] * n
    q[2], q[3] = "lost", "reflection"
    tracks = pd.DataFrame({"t": np.arange(n) / 10, "x0": u * 1e-3, "y0": 0.12,
                           "theta0": 0.0, "xt": u * 1e-3 - 0.03, "yt": 0.12, "quality": q,
                           "frame": np.arange(n)})  # fmt: skip
    tracks.loc[2, ["x0", "y0", "theta0", "xt", "yt"]] = np.nan
    tracks.to_csv(tmp_path / "clip.csv", index=False)
    return tmp_path / "clip.avi", tmp_path / "clip.csv"


def test_cli_writes_sheet_and_mp4(tmp_path, capsys):
    video, tracks = _clip_and_tracks(tmp_path)
    sheet, mp4 = tmp_path / "sheet.png", tmp_path / "o.mp4"
    rc = main([str(video), str(tracks), "--out", str(sheet), "--frames", "6", "--cols", "3",
               "--mp4", str(mp4)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    img = cv2.imread(str(sheet))
    assert img.shape == (2 * 240 + 4, 3 * 320 + 2 * 4, 3)
    # the CM marker is drawn where the track says (frame 0 at u=60, v=120): red ring pixels
    tile0 = img[:240, :320].astype(int)
    red = (tile0[..., 2] > 180) & (tile0[..., 1] < 80) & (tile0[..., 0] < 80)
    ys, xs = np.nonzero(red[:, :200])
    assert len(xs) and abs(np.median(xs) - 60) < 6 and abs(np.median(ys) - 120) < 6
    cap = cv2.VideoCapture(str(mp4))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    cap.release()


def test_cli_bad_tracks_is_one_line(tmp_path, capsys):
    video, _ = _clip_and_tracks(tmp_path)
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    rc = main([str(video), str(bad), "--out", str(tmp_path / "s.png")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "not a tracks table" in err
    assert not (tmp_path / "s.png").exists()


def test_contact_sheet_grid():
    tiles = [np.full((100, 200, 3), k * 40, np.uint8) for k in range(5)]
    sheet = contact_sheet(tiles, cols=2, tile_width=100)
    assert sheet.shape == (3 * 50 + 2 * 4, 2 * 100 + 4, 3)
    assert sheet[60, 110, 0] == 3 * 40 and sheet[-1, -1, 0] == 40  # tile 3; empty slot


def test_chain_pixels_follow_the_joint_angles():
    """The overlay's joint chain: the fitted chain's nose..tip in pixels where a row has
    phi1..phi3, NaN where it has none; a tracks table without joint angles draws none."""
    import pandas as pd

    from pipeline.camera import CameraModel, PinholeCamera
    from pipeline.model.kinematics import joint_positions
    from pipeline.vision.overlay import chain_pixels

    pin = PinholeCamera.default(640, 512)
    from pipeline.contract import Sidecar

    side = Sidecar.model_validate({
        "trial_id": "x", "joint": "JN1", "ks_gmm_per_deg": 100.0, "omega": 20.0,
        "xi_deg": 10.0, "calibration": pin.to_sidecar_calibration(),
        "tank_size_m": [5.0, 4.0]})  # fmt: skip
    cam = CameraModel.from_sidecar(side)
    tracks = pd.DataFrame({"x0": [2.0, 2.1], "y0": [2.0, 2.0], "theta0": [0.3, 0.3],
                           "phi1": [0.2, np.nan], "phi2": [-0.1, 0.0], "phi3": [0.3, 0.0]})
    px = chain_pixels(tracks, cam)
    kin = joint_positions(2.0, 2.0, 0.3, 0.2, -0.1, 0.3)
    want = cam.world_to_pixel(np.r_[kin["nose"][None], kin["joints"], kin["tip"][None]])
    np.testing.assert_allclose(px[0], want, atol=1e-9)
    assert np.isnan(px[1]).all()
    assert np.isnan(chain_pixels(tracks.drop(columns=["phi1"]), cam)).all()
