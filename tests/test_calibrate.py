"""pipeline.calibrate: tank-corner proposal, contract ordering, ambiguity, CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.calibrate import detect_corners, main, order_corners, propose_corners
from pipeline.camera import PinholeCamera
from pipeline.contract import load_sidecar
from pipeline.io import PipelineError


def _frame(width: int, height: int, cam_seed: int | None, look: str, seed: int):
    """Static virtual-tank frame (the median frame without the fish), its true corners
    (the waterline, contract order) and the camera."""
    from pipeline.synth.scene import Scene

    cam = PinholeCamera.default(width, height, seed=cam_seed)
    return Scene(cam, look=look, seed=seed).background, cam.tank_corners_px(), cam


def test_order_corners_contract_order():
    # virtual tank camera: image right = +x, image down = -y -> (0,0) is bottom-left
    truth = PinholeCamera.default(640, 512).tank_corners_px()
    assert truth[0, 0] < truth[1, 0] and truth[0, 1] > truth[3, 1]
    for perm in ([2, 0, 3, 1], [3, 2, 1, 0], [1, 2, 3, 0]):
        np.testing.assert_allclose(order_corners(truth[perm]), truth)
    # a tank seen in portrait: x (the long side) runs up the image's right side
    portrait = np.array([[100, 900], [400, 900], [400, 100], [100, 100]], float)
    np.testing.assert_allclose(order_corners(portrait[::-1]), portrait[[1, 2, 3, 0]])


# Both looks, two cameras and resolutions.  These renders include sides where the rim's
# outer edge or the waterline has almost no contrast, wall tiles in the wet band, and a
# floor grid line on the floor-to-wall line (what the old detector locked onto: 10-19 px
# off on the 1280-px views).  (1280, 1024, 11, "dark_on_light", 7) passes too (0.2 px);
# left out to keep the file fast.
@pytest.mark.parametrize("width,height,cam_seed,look,seed", [
    (640, 512, 0, "dark_on_light", 3),
    (640, 512, 0, "colour_on_blue", 4),
    (1280, 1024, 7, "colour_on_blue", 6),
])
def test_corner_accuracy_with_camera_model(width, height, cam_seed, look, seed):
    frame, truth, cam = _frame(width, height, cam_seed, look, seed)
    corners, frac = propose_corners(frame, camera_matrix=cam.K, dist_coeffs=cam.dist)
    err = np.hypot(*(corners - truth).T)
    assert np.median(err) <= 1.0 and err.max() <= 2.0, f"corner errors {err.round(2)} px"
    assert 0.3 < frac < 1.0


@pytest.mark.parametrize("look,seed", [("dark_on_light", 3), ("colour_on_blue", 4)])
def test_without_camera_model_never_silently_wrong(look, seed):
    # raw pixels: the lens bends the edges; the proposal is either right or flagged
    frame, truth, _ = _frame(640, 512, 0, look, seed)
    corners, _, info = detect_corners(frame)
    err = np.hypot(*(corners - truth).T)
    assert info["ambiguous"] or err.max() <= 5.0, f"silent corner errors {err.round(2)} px"
    assert err.max() <= 5.0  # on these renders the best guess is right anyway


def test_no_tank_structure_is_ambiguous():
    # one bright rectangle: a single edge per side, no rim / waterline / floor sequence
    img = np.full((512, 640, 3), 60, np.uint8)
    cv2.rectangle(img, (80, 60), (560, 450), (200, 200, 200), -1)
    with pytest.raises(PipelineError, match="by hand"):
        propose_corners(img)


def _write_clip(path, frame, n=8):
    h, w = frame.shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    rng = np.random.default_rng(0)
    for _ in range(n):
        noisy = np.clip(frame + rng.normal(0, 2, frame.shape), 0, 255).astype(np.uint8)
        vw.write(noisy)
    vw.release()


def test_cli_writes_valid_sidecar_and_overlay(tmp_path, capsys):
    frame, truth, cam = _frame(640, 512, 0, "colour_on_blue", 4)
    video = tmp_path / "JN1_w28_xi70.avi"
    _write_clip(video, frame)
    # --camera also takes a sidecar holding the camera model
    cam_json = tmp_path / "cam.json"
    cam_json.write_text(json.dumps({"calibration": {"camera_matrix": cam.K.tolist(),
                                                    "dist_coeffs": cam.dist.tolist()}}))
    rc = main([str(video), "--joint", "JN1", "--omega", "28", "--xi", "70", "--ks", "100",
               "--camera", str(cam_json)])
    assert rc == 0, capsys.readouterr().err
    assert "confidence" in capsys.readouterr().out
    side = load_sidecar(tmp_path / "JN1_w28_xi70.json")
    assert side.joint == "JN1" and side.omega == 28 and side.xi_deg == 70
    got = np.array(side.calibration.tank_corners_px)
    assert np.hypot(*(got - truth).T).max() <= 2.0  # through MJPG compression and noise
    png = cv2.imread(str(tmp_path / "JN1_w28_xi70.corners.png"))
    # the frame at its own size below a banner with the confidence
    assert png is not None and png.shape[1:] == frame.shape[1:]
    assert frame.shape[0] < png.shape[0] < 1.3 * frame.shape[0]


def test_cli_refusal_writes_only_its_overlay(tmp_path, capsys):
    img = np.full((512, 640, 3), 60, np.uint8)
    cv2.rectangle(img, (80, 60), (560, 450), (200, 200, 200), -1)
    video = tmp_path / "JN2_w20_xi10.avi"
    _write_clip(video, img, n=3)
    rc = main([str(video), "--joint", "JN2", "--omega", "20", "--xi", "10", "--ks", "100"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "JN2_w20_xi10" in err and "by hand" in err
    assert not (tmp_path / "JN2_w20_xi10.json").exists()
    assert not (tmp_path / "JN2_w20_xi10.corners.png").exists()
    # the picture of what was found and why it refuses, for a person to check
    rejected = tmp_path / "JN2_w20_xi10.corners.rejected.png"
    assert rejected.name in err
    png = cv2.imread(str(rejected))
    assert png is not None and png.shape[1:] == img.shape[1:] and png.shape[0] > img.shape[0]
    # the refusal banner above the frame: orange text on a dark band
    top = png[: png.shape[0] - img.shape[0]].astype(int)
    orange = (top[..., 2] > 200) & (top[..., 1] > 90) & (top[..., 1] < 190) & (top[..., 0] < 60)
    assert orange.sum() > 50


def _arenas(nx: int, ny: int, w: int = 1280, h: int = 1024, gap: int = 10) -> np.ndarray:
    """A frame holding nx x ny rectangular arenas (rim, dry wall, wet wall, floor)."""
    img = np.full((h, w, 3), 70, np.uint8)
    mx, my = w // 16, h // 16
    cw, ch = (w - 2 * mx) // nx, (h - 2 * my) // ny
    for i in range(nx):
        for j in range(ny):
            x0, y0 = mx + i * cw + gap, my + j * ch + gap
            x1, y1 = x0 + cw - 2 * gap, y0 + ch - 2 * gap
            for inset, colour in ((0, (215, 215, 215)), (12, (170, 170, 175)),
                                  (20, (150, 120, 90)), (30, (190, 160, 120))):
                cv2.rectangle(img, (x0 + inset, y0 + inset), (x1 - inset, y1 - inset), colour, -1)
    rng = np.random.default_rng(0)
    return np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("nx,ny", [(2, 2), (4, 1)])
def test_several_arenas_are_refused_not_outlined(nx, ny):
    # the outer box around all arenas has tank-like edges on its four sides; the walls
    # crossing it give it away
    _, _, info = detect_corners(_arenas(nx, ny))
    assert info["ambiguous"] and "several arenas" in info["why"] and "--roi" in info["why"]
    # one arena alone is not flagged so
    _, _, info = detect_corners(_arenas(1, 1))
    assert "several arenas" not in info["why"]


def test_cli_four_arenas_one_line_and_roi(tmp_path, capsys):
    video = tmp_path / "JN1_w28_xi70.avi"
    _write_clip(video, _arenas(2, 2), n=3)
    args = [str(video), "--joint", "JN1", "--omega", "28", "--xi", "70", "--ks", "100"]
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "several arenas" in err and "by hand" in err
    assert (tmp_path / "JN1_w28_xi70.corners.rejected.png").exists()
    assert not (tmp_path / "JN1_w28_xi70.json").exists()
    # --roi on the top-left arena: the corners found lie in it, in frame pixels
    rc = main([*args, "--roi", "60", "40", "600", "470", "--force"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    got = np.array(load_sidecar(tmp_path / "JN1_w28_xi70.json").calibration.tank_corners_px)
    assert (got[:, 0] > 60).all() and (got[:, 0] < 660).all()
    assert (got[:, 1] > 40).all() and (got[:, 1] < 510).all()
    assert not (tmp_path / "JN1_w28_xi70.corners.rejected.png").exists()  # stale refusal gone


def test_side_without_any_edge_is_a_refusal_not_a_numpy_error():
    # a band with no edge at all (a field, one arena's floor of several) once reached
    # np.max over an empty axis: "zero-size array to reduction operation maximum"
    from pipeline.calibrate.edges import _Lens, _side

    img = np.full((512, 640, 3), 120.0, np.float32)
    img += np.random.default_rng(0).normal(0, 0.5, img.shape).astype(np.float32)
    c = np.array([320.0, 256.0])
    with pytest.raises(PipelineError, match="no edge across the wall band.*by hand"):
        _side(img, _Lens(None, None), np.array([80.0, 450.0]), np.array([560.0, 450.0]), c, c,
              512)


def test_cli_rejects_non_video(tmp_path, capsys):
    bad = tmp_path / "notes.mp4"
    bad.write_text("not a video\n")
    rc = main([str(bad), "--joint", "JN4", "--omega", "24", "--xi", "70"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "notes.mp4" in err
    assert not (tmp_path / "notes.json").exists()


def test_cli_refuses_to_replace_an_existing_sidecar(tmp_path, capsys):
    video = tmp_path / "JN4_w24_xi70.avi"
    video.write_bytes(b"")  # never read: the guard comes first
    side = tmp_path / "JN4_w24_xi70.json"
    side.write_text('{"keep": "me"}')
    rc = main([str(video), "--joint", "JN4", "--omega", "24", "--xi", "70"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "--overwrite" in err and "JN4_w24_xi70.json" in err
    assert side.read_text() == '{"keep": "me"}'
