"""Virtual-tank renderer: video integrity, determinism, fish visibility, projection accuracy."""

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.camera import PinholeCamera
from pipeline.io import PipelineError
from pipeline.synth.fish_shape import fish_outline, polygon_area
from pipeline.synth.render import Renderer, frame_times, render_trial, reprojection_error_px
from pipeline.synth.video import video_info, write_video

FPS = 20.0


@pytest.fixture(scope="module")
def cam():
    return PinholeCamera.default(320, 256, seed=1)


@pytest.fixture(scope="module")
def truth():
    t = np.arange(0.0, 0.6 + 1e-9, 0.01)
    w = 2 * np.pi * 2.2
    return pd.DataFrame({
        "t": t, "x0": 2.0 + 0.3 * t, "y0": 2.0 + 0.05 * t, "theta0": 0.05 * np.sin(w * t),
        "phi1": 0.4 * np.sin(w * t - 0.5), "phi2": 0.5 * np.sin(w * t - 1.2),
        "phi3": 0.4 * np.sin(w * t - 2.0),
    })  # fmt: skip


def _fish_mask(cam, pose):
    o = fish_outline(*pose)
    m = np.zeros((cam.height, cam.width), np.uint8)
    for part in ("body", "fin"):
        cv2.fillPoly(m, [np.round(cam.project_xy(o[part])).astype(np.int32)], 1)
    return m.astype(bool)


def test_video_frame_count_and_fps(tmp_path, cam, truth):
    frames = render_trial(truth, look="colour_on_blue", camera=cam, fps=FPS, seed=2)
    n = write_video(tmp_path / "a.mp4", frames, FPS)
    assert n == len(frame_times(truth, FPS)) == 13  # 0.6 s at 20 fps, frame 0 at t = 0
    info = video_info(tmp_path / "a.mp4")
    assert info == {"frames": 13, "fps": pytest.approx(FPS), "width": 320, "height": 256}
    cap = cv2.VideoCapture(str(tmp_path / "a.mp4"))
    decoded = 0
    while cap.read()[0]:
        decoded += 1
    cap.release()
    assert decoded == 13
    # MJPG in .avi as the alternative container
    frames = render_trial(truth, look="dark_on_light", camera=cam, fps=FPS, seed=2, n_frames=4)
    assert write_video(tmp_path / "b.avi", frames, FPS) == 4
    assert video_info(tmp_path / "b.avi")["frames"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mp4", "b.avi"]  # no temporaries


def test_failed_write_leaves_nothing(tmp_path):
    def bad():
        yield np.zeros((64, 64, 3), np.uint8)
        yield np.zeros((32, 32, 3), np.uint8)

    with pytest.raises(PipelineError, match="size"):
        write_video(tmp_path / "x.mp4", bad(), FPS)
    assert list(tmp_path.iterdir()) == []


def test_deterministic_for_a_seed(cam, truth):
    a = list(render_trial(truth, look="colour_on_blue", camera=cam, fps=FPS, seed=7, n_frames=3))
    b = list(render_trial(truth, look="colour_on_blue", camera=cam, fps=FPS, seed=7, n_frames=3))
    c = list(render_trial(truth, look="colour_on_blue", camera=cam, fps=FPS, seed=8, n_frames=3))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert np.abs(a[0].astype(int) - c[0].astype(int)).mean() > 1.0
    assert not np.array_equal(a[0], a[1])  # noise, caustics and the fish change per frame


@pytest.mark.parametrize("look", ["dark_on_light", "colour_on_blue"])
def test_fish_differs_from_background_where_it_is(cam, look):
    r = Renderer(cam, look=look, seed=3, noise=0.0, glare_strength=0.0, shadow=0.0)
    pose = np.array([2.5, 2.0, 0.3, 0.2, 0.2, 0.2])
    with_fish = r.render(0.5, pose[None]).astype(int)
    empty = r.render(0.5, np.full((1, 6), np.nan)).astype(int)
    diff = np.abs(with_fish - empty).sum(axis=2)
    body = _fish_mask(cam, pose)
    inner = cv2.erode(body.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    far = ~cv2.dilate(body.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.median(diff[inner]) > 60  # the robot stands out from the floor
    assert diff[far].max() == 0  # and changes nothing elsewhere
    # the coverage-weighted silhouette has the fish's projected area
    o = fish_outline(*pose)
    area_px = sum(polygon_area(cam.project_xy(o[k])) for k in ("body", "fin"))
    assert diff.sum() / np.median(diff[inner]) == pytest.approx(area_px, rel=0.2)


def test_reprojection_error_below_half_pixel():
    cam = PinholeCamera.default(640, 512, seed=5)
    err = reprojection_error_px(cam, n_poses=12)
    assert err["mask_max_px"] < 0.5
    assert err["calib_max_px"] < 0.01 and err["calib_max_mm"] < 1.0
    deep = reprojection_error_px(cam, n_poses=6, swim_depth_m=0.05)
    assert deep["mask_max_px"] < 0.5 and deep["calib_max_mm"] < 1.0


def test_glare_blows_out_the_blue_look(cam):
    r = Renderer(cam, look="colour_on_blue", seed=4, noise=0.0)
    frame = r.render(0.3, np.full((1, 6), np.nan))
    mask = r.scene.glare_mask(0.5)
    assert mask.any()
    assert (frame[mask] == 255).all(axis=1).mean() > 0.05
    # caustics move: two instants differ on the floor even without noise and fish
    later = r.render(1.3, np.full((1, 6), np.nan))
    floor = r.scene.water_mask & ~r.scene.glare_mask(0.05)
    assert np.abs(frame[floor].astype(int) - later[floor].astype(int)).mean() > 1.0


def test_motion_blur_spreads_the_tail(cam, truth):
    sharp = Renderer(cam, look="dark_on_light", seed=3, noise=0.0, n_subframes=1)
    blur = Renderer(cam, look="dark_on_light", seed=3, noise=0.0, n_subframes=5)
    f1 = next(render_trial(truth, look="", camera=cam, fps=FPS, renderer=sharp, exposure=0.04))
    f5 = next(render_trial(truth, look="", camera=cam, fps=FPS, renderer=blur, exposure=0.04))
    g1 = cv2.cvtColor(f1, cv2.COLOR_BGR2GRAY).astype(int)
    g5 = cv2.cvtColor(f5, cv2.COLOR_BGR2GRAY).astype(int)
    assert np.abs(g1 - g5).max() > 20  # the fast tail is smeared differently


def test_session_scene_is_shared_and_phased_by_the_lab_clock(cam):
    a = Renderer(cam, look="colour_on_blue", seed=1, scene_seed=9, noise=0.0)
    b = Renderer(cam, look="colour_on_blue", seed=2, scene_seed=9, noise=0.0, time_offset=40.0)
    c = Renderer(cam, look="colour_on_blue", seed=1, scene_seed=10, noise=0.0)
    assert a.scene is b.scene  # built once per process for the session
    assert not a.scene.background.flags.writeable  # shared: read-only
    assert not np.array_equal(a.scene.background, c.scene.background)
    empty = np.full((1, 6), np.nan)
    fa, fb = a.render(0.5, empty), b.render(0.5, empty)
    # same tank, but its caustics and glare are at another phase in the other trial
    assert np.abs(fa.astype(int) - fb.astype(int)).mean() > 1.0
    np.testing.assert_array_equal(b.render(0.5, empty), a.render(40.5, empty))


def test_threaded_encoder_writes_the_same_video(tmp_path, cam, truth):
    frames = list(render_trial(truth, look="dark_on_light", camera=cam, fps=FPS, seed=2))
    assert write_video(tmp_path / "t.mp4", iter(frames), FPS, threaded=True) == len(frames)
    assert write_video(tmp_path / "u.mp4", iter(frames), FPS, threaded=False) == len(frames)
    assert (tmp_path / "t.mp4").read_bytes() == (tmp_path / "u.mp4").read_bytes()

    def failing():
        yield frames[0]
        yield frames[1]
        raise RuntimeError("renderer failed")

    with pytest.raises(RuntimeError, match="renderer failed"):
        write_video(tmp_path / "x.mp4", failing(), FPS)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.mp4", "u.mp4"]


def test_light_box_changes_no_pixel(cam, truth):
    """Lighting only the caustics' box (uniform drift outside) equals the whole map."""
    pose = np.array([[2.5, 2.0, 0.3, 0.2, 0.2, 0.2]])
    for look in ("dark_on_light", "colour_on_blue"):
        boxed = Renderer(cam, look=look, seed=3)
        whole = Renderer(cam, look=look, seed=3)
        assert boxed._lit_box is not None
        whole._lit_box = None
        for t in (0.0, 0.7, 3.1):
            np.testing.assert_array_equal(boxed.render(t, pose), whole.render(t, pose))
