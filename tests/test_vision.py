"""Tracking stage (pipeline.vision): truth recovery and robustness on virtual-tank clips.

The clips are rendered once per session into a temporary folder (640x512, 30 fps, 4 s,
the fish already swimming): a dark robot on a light floor, and a coloured robot on a blue
floor with glare and strong caustics.  Derived clips add distractors, blank out the fish,
reverse time, lie about the frame rate, truncate the file, or put the fish below the
water surface.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.camera import PinholeCamera
from pipeline.io import read_csv
from pipeline.model.kinematics import joint_positions
from pipeline.synth.render import Renderer, frame_times, subframe_poses
from pipeline.synth.video import write_video
from pipeline.vision import VisionOptions, track_video
from pipeline.vision.bench import measure_throughput
from pipeline.vision.cli import main as vision_main

W, H, FPS = 640, 512, 30.0
SECONDS = 4.0


# --------------------------------------------------------------------------------------
# clip factory
# --------------------------------------------------------------------------------------


def swim(seconds: float, *, start=(1.0, 1.8), heading_deg: float = 8.0, speed: float = 0.3,
         f_tail: float = 2.0) -> pd.DataFrame:
    """A steady swim with a travelling body wave, sampled densely (240 Hz).

    A parametric gait rather than the simulator keeps the tests independent of the model
    (and of its JIT warm-up); the tracker only sees the rendered images.
    """
    t = np.arange(0.0, seconds + 0.1, 1.0 / 240.0)
    w = 2 * np.pi * f_tail
    h = math.radians(heading_deg)
    theta = h + 0.06 * np.sin(w * t)
    df = pd.DataFrame({
        "t": t,
        "x0": start[0] + speed * t * math.cos(h),
        "y0": start[1] + speed * t * math.sin(h) + 0.005 * np.sin(w * t - 1.0),
        "theta0": theta,
        "phi1": 0.45 * np.sin(w * t - 0.6),
        "phi2": 0.50 * np.sin(w * t - 1.4),
        "phi3": 0.40 * np.sin(w * t - 2.2),
    })  # fmt: skip
    tip = joint_positions(df.x0, df.y0, df.theta0, df.phi1, df.phi2, df.phi3)["tip"]
    df["xt"], df["yt"] = tip[:, 0], tip[:, 1]
    return df


class Clip:
    """Frames, truth and sidecar of one synthetic trial (frames kept for derivations)."""

    def __init__(self, look: str, *, seconds: float = SECONDS, depth: float = 0.0,
                 seed: int = 0, **gait) -> None:  # fmt: skip
        self.dense = swim(seconds, **gait)
        self.camera = PinholeCamera.default(W, H)
        self.renderer = Renderer(self.camera, look=look, seed=seed, swim_depth_m=depth)
        self.times = frame_times(self.dense, FPS)
        self.poses = subframe_poses(self.dense, self.times, exposure=0.5 / FPS,
                                    n_subframes=self.renderer.n_subframes)  # fmt: skip
        self.frames = [self.render(i) for i in range(len(self.times))]
        self.truth = pd.DataFrame({
            c: np.interp(self.times, self.dense.t, self.dense[c])
            for c in ("t", "x0", "y0", "theta0", "xt", "yt")
        })  # fmt: skip
        self.look = look
        self.sidecar = {
            "trial_id": "x", "joint": "JN1", "ks_gmm_per_deg": 10.0, "omega": 28.0,
            "xi_deg": 70.0, "fps": FPS,
            "calibration": self.camera.to_sidecar_calibration(swim_depth_m=depth),
            "tank_size_m": [5.0, 4.0],
        }  # fmt: skip

    def render(self, i: int, *, fish: bool = True) -> np.ndarray:
        """Frame ``i``, with or without the fish (the same noise and light either way)."""
        poses = self.poses[i] if fish else np.full_like(self.poses[i], np.nan)
        return self.renderer.render(float(self.times[i]), poses, frame_index=i)

    def write(self, folder: Path, trial_id: str, *, frames: list[np.ndarray] | None = None,
              suffix: str = ".mp4", container_fps: float = FPS,
              sidecar: dict | None = None) -> Path:  # fmt: skip
        folder.mkdir(parents=True, exist_ok=True)
        video = folder / f"{trial_id}{suffix}"
        write_video(video, frames if frames is not None else self.frames, container_fps)
        side = dict(sidecar if sidecar is not None else self.sidecar, trial_id=trial_id)
        (folder / f"{trial_id}.json").write_text(json.dumps(side))
        return video


@pytest.fixture(scope="session")
def clips() -> dict[str, Clip]:
    return {
        "dark": Clip("dark_on_light", seed=3),
        "blue": Clip("colour_on_blue", seed=6, start=(1.2, 2.4), heading_deg=-12.0),
    }


@pytest.fixture(scope="session")
def folder(tmp_path_factory, clips) -> Path:
    root = tmp_path_factory.mktemp("vision_videos")
    for name, clip in clips.items():
        clip.write(root, name)
    return root


def _errors(tracks: pd.DataFrame, truth: pd.DataFrame) -> dict[str, np.ndarray]:
    n = min(len(tracks), len(truth))
    tk, tr = tracks.iloc[:n], truth.iloc[:n]
    ok = (tk.quality == "ok").to_numpy()
    pos = np.hypot(tk.x0 - tr.x0, tk.y0 - tr.y0).to_numpy()
    head = np.degrees(np.abs(np.angle(np.exp(1j * (tk.theta0 - tr.theta0).to_numpy()))))
    tip = np.hypot(tk.xt - tr.xt, tk.yt - tr.yt).to_numpy()
    return {"ok": ok, "pos": pos, "head": head, "tip": tip}


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(v**2)))


# --------------------------------------------------------------------------------------
# accuracy
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("look", ["dark", "blue"])
def test_recovers_truth(folder, clips, look):
    """Head-link CM, heading and fin tip against truth, both looks (640x512)."""
    res = track_video(folder / f"{look}.mp4", folder / f"{look}.json")
    tracks = res.tracks
    assert list(tracks.columns[:7]) == ["t", "x0", "y0", "theta0", "xt", "yt", "quality"]
    assert len(tracks) == len(clips[look].frames)
    np.testing.assert_allclose(tracks.t, np.arange(len(tracks)) / FPS)
    e = _errors(tracks, clips[look].truth)
    assert e["ok"].mean() >= 0.95, res.summary["quality_counts"]
    assert res.summary["lost"] == 0
    ok = e["ok"]
    # at 640x512 a pixel is 8.7 mm: the soft-mask moments reach a few tenths of it
    assert _rms(e["pos"][ok]) < 0.006, _rms(e["pos"][ok])
    assert _rms(e["head"][ok]) < 1.5, _rms(e["head"][ok])
    assert np.nanmedian(e["tip"][ok]) < 0.025, np.nanmedian(e["tip"][ok])
    assert res.summary["fps_used"] == FPS and not res.summary["warnings"]


def test_swim_depth_changes_the_pose_appropriately(tmp_path):
    """Fish 0.15 m below the corners' plane: right with the sidecar's swim_depth_m, and
    pulled towards the camera's nadir (by ~d tan(theta_water)) when it is left out."""
    depth = 0.15
    clip = Clip("dark_on_light", seconds=3.0, depth=depth, seed=5, start=(0.9, 1.0),
                heading_deg=20.0)
    video = clip.write(tmp_path, "deep")
    flat = dict(clip.sidecar, calibration=dict(clip.sidecar["calibration"], swim_depth_m=0.0))
    clip.write(tmp_path / "flat", "deep", sidecar=flat)
    right = track_video(video, tmp_path / "deep.json")
    wrong = track_video(tmp_path / "flat" / "deep.mp4", tmp_path / "flat" / "deep.json")
    assert right.summary["swim_depth_m"] == pytest.approx(depth)
    e_right = _errors(right.tracks, clip.truth)
    assert _rms(e_right["pos"][e_right["ok"]]) < 0.008
    # radial error w.r.t. the nadir below the camera: negative = closer to the nadir
    nadir = clip.camera.centre[:2]
    tr = clip.truth
    radial = np.c_[tr.x0 - nadir[0], tr.y0 - nadir[1]]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    d_wrong = np.c_[wrong.tracks.x0 - tr.x0, wrong.tracks.y0 - tr.y0]
    d_right = np.c_[right.tracks.x0 - tr.x0, right.tracks.y0 - tr.y0]
    r_wrong = np.nanmean((d_wrong * radial).sum(1))
    r_right = np.nanmean((d_right * radial).sum(1))
    # expected pull: depth * tan(refracted angle) at the fish's distance from the nadir
    dist = np.hypot(tr.x0 - nadir[0], tr.y0 - nadir[1]).mean()
    sin_a = dist / math.hypot(dist, clip.camera.centre[2])
    expected = depth * math.tan(math.asin(sin_a / 1.333))
    assert r_wrong == pytest.approx(-expected, rel=0.3)
    assert abs(r_right) < 0.25 * expected


# --------------------------------------------------------------------------------------
# robustness
# --------------------------------------------------------------------------------------


def _world_ellipse(frame: np.ndarray, cam: PinholeCamera, centre, axes_m, angle_deg,
                   colour) -> None:  # fmt: skip
    """Paint a filled ellipse given in tank metres (projected through the camera)."""
    a, b = axes_m
    ang = math.radians(angle_deg)
    s = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    pts = np.c_[a * np.cos(s), b * np.sin(s)] @ np.array(
        [[math.cos(ang), math.sin(ang)], [-math.sin(ang), math.cos(ang)]]
    )
    uv = cam.project_xy(pts + np.asarray(centre))
    cv2.fillPoly(frame, [np.round(uv * 16).astype(np.int32)], colour, cv2.LINE_AA, 4)


def test_distractors_do_not_capture_the_track(tmp_path, clips):
    """A dark fish-sized blob (frames 0-35, also at the initial global search) and a bright
    glare blob over the fish (frames 70-75): never tracked as the fish."""
    clip = clips["dark"]
    frames = [f.copy() for f in clip.frames]
    tr = clip.truth
    u, v = np.round(clip.camera.project_xy(np.array([tr.x0[0], tr.y0[0]]))).astype(int)
    dark = tuple(float(c) for c in frames[0][v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).mean(0))
    for i in range(0, 36):
        # same darkness and area as the robot, a blunter shape, 0.8 m to the side
        _world_ellipse(frames[i], clip.camera, (tr.x0[0] + 0.4, tr.y0[0] - 0.8), (0.2, 0.065),
                       20, dark)  # fmt: skip
    for i in range(70, 76):
        _world_ellipse(frames[i], clip.camera, (tr.xt[i], tr.yt[i] + 0.05), (0.12, 0.06), 0,
                       (255, 255, 255))  # fmt: skip
    video = clip.write(tmp_path, "distract", frames=frames)
    res = track_video(video, tmp_path / "distract.json")
    e = _errors(res.tracks, tr)
    ok = e["ok"]
    # wherever a frame is "ok" it is the fish, to within a few mm
    assert np.nanmax(e["pos"][ok]) < 0.02, np.nanmax(e["pos"][ok])
    assert ok[:36].mean() > 0.9
    # the glare blob hides the fin: the pose is still measured (or the frame flagged),
    # and the fin tip is not invented at the glare's edge
    q = res.tracks.quality.to_numpy()
    for i in range(70, 76):
        assert q[i] in ("reflection", "ok")
        if q[i] == "ok":
            assert e["pos"][i] < 0.01
    tip = e["tip"][70:76]
    assert np.isnan(tip).sum() >= 3, tip  # mostly: no tip while the fin is hidden
    assert np.all(np.isnan(tip) | (tip < 0.04)), tip


def test_no_head_tail_flip(folder, tmp_path, clips):
    """The heading follows the head in every frame, even when the fish swims backwards in
    time (video reversed: the swimming direction then says tail-first, the body shape
    says head-first) -- and the disagreement is reported, not silently resolved."""
    res = track_video(folder / "dark.mp4", folder / "dark.json")
    e = _errors(res.tracks, clips["dark"].truth)
    assert np.nanmax(e["head"][e["ok"]]) < 20.0
    assert not res.summary["head_tail"]["corrected"]
    clip = clips["blue"]
    back = clip.write(tmp_path, "backwards", frames=clip.frames[::-1])
    rev = track_video(back, tmp_path / "backwards.json")
    truth_rev = clip.truth.iloc[::-1].reset_index(drop=True)
    e = _errors(rev.tracks, truth_rev)
    assert e["ok"].mean() > 0.9
    assert np.nanmax(e["head"][e["ok"]]) < 20.0, "head and tail swapped"
    assert any("head-tail" in w for w in rev.summary["warnings"])


def test_lost_frames_are_flagged_and_tracking_resumes(tmp_path, clips):
    """Frames without the fish: quality 'lost', NaN coordinates (never invented), and the
    track picks the fish up again right after."""
    blank = tuple(range(50, 60))
    clip = clips["dark"]
    frames = [clip.render(i, fish=False) if i in blank else f for i, f in enumerate(clip.frames)]
    video = clip.write(tmp_path, "gap", frames=frames)
    res = track_video(video, tmp_path / "gap.json")
    q = res.tracks.quality.to_numpy()
    lost = set(np.flatnonzero(q == "lost"))
    assert lost == set(blank)
    assert res.tracks.loc[list(blank), ["x0", "y0", "theta0", "xt", "yt"]].isna().all().all()
    e = _errors(res.tracks, clip.truth)
    after = np.arange(60, len(q))
    assert e["ok"][after].mean() > 0.95
    assert _rms(e["pos"][after][e["ok"][after]]) < 0.006
    assert res.summary["lost"] == len(blank)


def test_wall_flag(tmp_path):
    """Swimming into the tank wall: 'wall' once the silhouette reaches the edge, not before."""
    clip = Clip("dark_on_light", seconds=2.5, seed=2, start=(0.6, 2.0), heading_deg=180.0,
                speed=0.25)  # fmt: skip
    video = clip.write(tmp_path, "wall")
    res = track_video(video, tmp_path / "wall.json")
    q = res.tracks.quality.to_numpy()
    nose_x = (clip.truth.x0 + 0.19 * np.cos(clip.truth.theta0)).to_numpy()
    away = nose_x > 0.1
    # away from the wall: never "wall" (a frame whose head window is misshapen by the
    # floor's glare may be "reflection": that is the shape check, not the wall's)
    assert not np.any(q[away] == "wall")
    assert np.mean(q[away] == "ok") > 0.9
    assert np.all(q[nose_x < -0.05] == "wall")


def test_fps_mismatch_sidecar_wins(tmp_path, clips, capsys):
    """Container 25 fps, sidecar 30 fps: t = frame / 30, a warning in the summary, a line
    on stderr and a non-zero exit (unless --allow-fps-mismatch)."""
    clip = clips["dark"]
    clip.write(tmp_path / "v", "wrongfps", container_fps=25.0)
    res = track_video(tmp_path / "v" / "wrongfps.mp4", tmp_path / "v" / "wrongfps.json")
    assert res.summary["fps_container"] == pytest.approx(25.0)
    assert res.summary["fps_used"] == pytest.approx(30.0)
    np.testing.assert_allclose(res.tracks.t.to_numpy(), np.arange(len(res.tracks)) / 30.0)
    assert any("fps mismatch" in w for w in res.summary["warnings"])
    code = vision_main(["--videos", str(tmp_path / "v"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 1 and "fps mismatch" in err and "wrongfps.json" in err
    assert (tmp_path / "out" / "wrongfps.csv").is_file()
    code = vision_main(["--videos", str(tmp_path / "v"), "--out", str(tmp_path / "out"),
                        "--allow-fps-mismatch"])  # fmt: skip
    assert code == 0


def test_truncated_video(tmp_path, clips, capsys):
    """An .avi cut at 60 %: the frames that decode are tracked, the rest flagged lost, the
    summary and stderr say where decoding stopped, exit status 1."""
    clip = clips["dark"]
    video = clip.write(tmp_path, "cut", suffix=".avi")
    data = video.read_bytes()
    video.write_bytes(data[: int(0.6 * len(data))])
    code = vision_main(["--videos", str(tmp_path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 1
    assert "cut.avi" in err and "truncated" in err
    tracks = read_csv(tmp_path / "out" / "cut.csv")
    summary = json.loads((tmp_path / "out" / "cut.json").read_text())
    assert summary["truncated"] and 0 < summary["frames_decoded"] < len(clip.frames)
    assert len(tracks) == len(clip.frames)  # the header's count: the rest is flagged
    n_dec = summary["frames_decoded"]
    assert (tracks.quality.iloc[n_dec:] == "lost").all()
    assert tracks.x0.iloc[n_dec:].isna().all()
    assert (tracks.quality.iloc[:n_dec] == "ok").mean() > 0.9
    assert any("decoding stopped after frame" in w for w in summary["warnings"])


def test_bad_inputs_one_line_each_others_processed(tmp_path, clips, capsys):
    """Non-video file, missing sidecar, invalid sidecar: one line each naming the file,
    no output for them, the good trial still tracked, exit status 1."""
    clips["dark"].write(tmp_path, "good")
    (tmp_path / "junk.mp4").write_bytes(os.urandom(5000))
    (tmp_path / "junk.json").write_text(json.dumps(dict(clips["dark"].sidecar, trial_id="junk")))
    clips["dark"].write(tmp_path, "nosidecar")
    (tmp_path / "nosidecar.json").unlink()
    clips["dark"].write(tmp_path, "badside", sidecar=dict(clips["dark"].sidecar, omega="fast"))
    out = tmp_path / "out"
    code = vision_main(["--videos", str(tmp_path), "--out", str(out)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert code == 1
    assert any("junk.mp4" in ln and "cannot open" in ln for ln in err)
    assert any("nosidecar.mp4" in ln and "no sidecar" in ln for ln in err)
    assert any("badside.json" in ln and "omega" in ln for ln in err)
    assert len(err) == 3
    assert (out / "good.csv").is_file() and (out / "good.json").is_file()
    for tid in ("junk", "nosidecar", "badside"):
        assert not (out / f"{tid}.csv").exists() and not (out / f"{tid}.json").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left


def test_fish_never_found(tmp_path, clips, capsys):
    """A video of the empty tank: an error naming the file, no output."""
    empty = [np.ascontiguousarray(clips["dark"].frames[0][::-1, ::-1]) for _ in range(40)]
    clips["dark"].write(tmp_path, "empty", frames=empty)
    code = vision_main(["--videos", str(tmp_path), "--out", str(tmp_path / "out"), "empty"])
    err = capsys.readouterr().err
    assert code == 1 and "empty.mp4" in err and "fish never found" in err
    assert not (tmp_path / "out" / "empty.csv").exists()


# --------------------------------------------------------------------------------------
# interface
# --------------------------------------------------------------------------------------


def test_cli_help_and_outputs(folder, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        vision_main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--videos" in text and "--out" in text and "Exit status" in text
    out = tmp_path / "tracks"
    opts_file = tmp_path / "vision.yaml"
    opts_file.write_text("background:\n  samples: 12\nrecovery:\n  motion:\n    along_mm: 1.5\n")
    code = vision_main(["--videos", str(folder), "--out", str(out), "blue",
                        "--figures", str(tmp_path / "fig"), "--options", str(opts_file),
                        "--samples", "14"])  # fmt: skip
    assert code == 0
    # the resolved options (file, then the flags given) are the tracks' provenance
    prov = {ln[2:].split(": ", 1)[0]: ln[2:].split(": ", 1)[1]
            for ln in (out / "blue.csv").read_text().splitlines() if ln.startswith("# ")}
    used = json.loads(prov["parameters"])["options"]
    assert used["background"]["samples"] == 14
    assert used["recovery"]["motion"]["along_mm"] == 1.5
    assert VisionOptions.from_dict(used) == VisionOptions().with_changes(
        background={"samples": 14}, recovery={"motion": {"along_mm": 1.5}})
    tracks = read_csv(out / "blue.csv")
    assert set(["t", "x0", "y0", "theta0", "xt", "yt", "quality"]) <= set(tracks.columns)
    assert set(tracks.quality) <= {"ok", "lost", "wall", "reflection"}
    summary = json.loads((out / "blue.json").read_text())
    assert summary["frames_decoded"] == len(tracks) and summary["fps_used"] == FPS
    assert (tmp_path / "fig" / "tracks_blue.png").is_file()
    head = (out / "blue.csv").read_text().splitlines()[0]
    assert head.startswith("# ")  # provenance header


def test_result_api_plot_overlay_and_throughput(folder):
    res = track_video(folder / "dark.mp4", folder / "dark.json",
                      options=VisionOptions(work={"overlay_frames": (10,)}))  # fmt: skip
    df = res.to_pandas()
    df.loc[0, "x0"] = -1.0
    assert res.tracks.loc[0, "x0"] != -1.0  # a copy
    fig = res.plot()
    assert len(fig.axes) == 2
    frame = np.zeros((H, W, 3), np.uint8)
    img = res.overlay(frame, 10)
    assert img.shape == frame.shape and img.any()  # something was drawn
    m = measure_throughput(folder / "dark.mp4", folder / "dark.json")
    assert m["decode_fps"] > 0 and m["tracking_fps"] > 0
    assert m["ratio"] == pytest.approx(m["tracking_fps"] / m["decode_fps"])


def test_cli_prints_and_checks_options(tmp_path, capsys):
    """--print-options prints the defaults as YAML that loads back as the defaults; a
    misspelt key in --options is one line naming the file and the key, exit 2."""
    import yaml

    assert vision_main(["--print-options"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert VisionOptions.from_dict(printed) == VisionOptions()
    assert set(printed) >= {"background", "flags", "recovery", "trajectory", "decoder"}
    assert set(printed["recovery"]) >= {"fit", "motion", "stretch", "relaxed"}
    bad = tmp_path / "bad.yaml"
    bad.write_text("recovery:\n  motion:\n    alongmm: 1.0\n")
    assert vision_main(["--options", str(bad), "--videos", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "recovery.motion.alongmm" in err[0]


def _hotspot(frame: np.ndarray, centre_px: np.ndarray, r0: float, r1: float) -> np.ndarray:
    """A static specular hotspot: reflected light added to the scene (the same in every
    channel), strong enough within ``r0`` px that fish and floor both clip at 255,
    fading out by ``r1``."""
    h, w = frame.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - centre_px[0], yy - centre_px[1])
    glare = 300.0 * np.clip((r1 - r) / (r1 - r0), 0.0, 1.0)[..., None] ** 1.5
    return np.clip(np.round(frame.astype(np.float32) + glare), 0, 255).astype(np.uint8)


def test_saturated_hotspot_hides_the_head_frames_flagged(tmp_path, clips):
    """The robot swims into a static saturated glare hotspot (it is in the background
    too: the fish vanishes inside it, the silhouette ends at its edge).  No frame whose
    pose the hotspot corrupts is left ``ok``: those frames are ``reflection`` (or lost),
    and the frames in clear view stay ``ok``."""
    clip = clips["dark"]
    tr = clip.truth
    k = int(0.55 * len(tr))
    centre = clip.camera.project_xy(np.array([tr.x0[k] + 0.12, tr.y0[k] + 0.03]))
    mpp = 5.0 / W
    frames = [_hotspot(f, centre, 0.08 / mpp, 0.16 / mpp) for f in clip.frames]
    video = clip.write(tmp_path, "hotspot", frames=frames)
    res = track_video(video, tmp_path / "hotspot.json")
    e = _errors(res.tracks, tr)
    q = res.tracks.quality.to_numpy()
    ok = e["ok"]
    # ok frames are the fish to within ~a pixel (8.7 mm at this resolution)
    assert np.nanmax(e["pos"][ok]) < 0.012, np.nanmax(e["pos"][ok])
    # the head inside the hotspot: flagged, never silently ok
    nose = np.c_[tr.x0 + 0.19 * np.cos(tr.theta0), tr.y0 + 0.19 * np.sin(tr.theta0)]
    nose_px = clip.camera.project_xy(nose)
    inside = np.hypot(*(nose_px - centre).T) < 0.08 / mpp
    assert inside.sum() >= 5
    assert not np.any(q[: len(inside)][inside] == "ok")
    assert (q == "reflection").sum() >= inside.sum()
    # far from it: ok
    far = np.hypot(*(nose_px - centre).T) > 0.5 / mpp
    assert ok[: len(far)][far].mean() > 0.9


def test_recovery_is_lazy_on_a_clean_clip(folder):
    """The head template is built and calibrated only when some frame needs a fit: with
    nothing flagged and no ok frame to refine, nothing runs (no template, no calibration
    fit, no candidate fit)."""
    res = track_video(folder / "dark.mp4", folder / "dark.json",
                      options=VisionOptions(recovery={"refine_ok": False,
                                                      "refine_every_ok": False}))  # fmt: skip
    rec = res.summary["glare_recovery"]
    assert res.summary["quality_counts"]["reflection"] == 0
    assert rec["candidates"] == 0
    assert rec["calibrated"] is False and rec["template_frames"] == 0
    assert "calibration_frames" not in rec and "fits_reused" not in rec
    assert (res.tracks.pose_fit == 0).all() and res.tracks.fit_resid.isna().all()
    # with refine_ok the ok frames touched by glare are refined: calibrated for them only
    rec = track_video(folder / "dark.mp4", folder / "dark.json",
                      options=VisionOptions(recovery={"refine_every_ok": False})
                      ).summary["glare_recovery"]  # fmt: skip
    assert rec["calibrated"] is (rec["candidates"] > 0)


def test_tracked_frames_are_handed_back(folder, monkeypatch):
    """Once a segment's heading is checked, the tracker holds no decoded frame it has
    tracked (the last one aside): every frame held pushes the decoder's next frames into
    memory out of cache (20 held cost the decoder 0.12 s on a 412-frame trial)."""
    import weakref

    from pipeline.vision.follow import Follower

    seen: list[tuple[int, weakref.ref]] = []
    held: list[tuple[int, int]] = []
    track_frame = Follower.track_frame

    def spy(self, slot, raw):
        # frames tracked before this one and still alive: held by the tracker (the
        # reader's queue holds only frames not yet tracked)
        held.append((slot, sum(r() is not None for _, r in seen[:-1])))
        out = track_frame(self, slot, raw)
        plane = raw.planes[0] if hasattr(raw, "planes") else raw
        seen.append((slot, weakref.ref(plane)))
        return out

    monkeypatch.setattr(Follower, "track_frame", spy)
    res = track_video(folder / "dark.mp4", folder / "dark.json",
                      options=VisionOptions(decoder={"decoder": "pyav"}))  # fmt: skip
    assert res.summary["decoder"] == "pyav"
    counts = np.array([n for slot, n in held if slot >= 20])
    assert counts.size > 50
    # the ring of the head-tail check (6 frames of a new segment) at most
    assert counts.max() <= 6, counts.max()
    assert np.median(counts) <= 1


def test_glints_on_the_head_recovered_within_a_pixel(tmp_path, clips):
    """Specular glints (small bright spots, blurred) sparkle on and around the robot's
    head for 40 frames.  The frames the censored head-template fit recovers (``pose_fit``
    1) or refines (2) must be the fish to within a pixel (7.8 mm here); some must be."""
    clip = clips["dark"]
    tr = clip.truth
    rng = np.random.default_rng(1)
    a, b = 40, 80
    frames = []
    h, w = clip.frames[0].shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    for i, f in enumerate(clip.frames):
        if a <= i < b:
            f = f.astype(np.float32)
            th = tr.theta0[i]
            c, sn = math.cos(th), math.sin(th)
            for _ in range(6):
                s, t = rng.uniform(0.0, 0.26), rng.uniform(-0.04, 0.04)
                p = clip.camera.project_xy(np.array([tr.x0[i] + s * c - t * sn,
                                                     tr.y0[i] + s * sn + t * c]))  # fmt: skip
                g = np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * 1.2**2))
                f += 140.0 * g[..., None]
            f = np.clip(np.round(f), 0, 255).astype(np.uint8)
        frames.append(f)
    video = clip.write(tmp_path, "glint", frames=frames)
    res = track_video(video, tmp_path / "glint.json")
    e = _errors(res.tracks, tr)
    pf = res.tracks.pose_fit.to_numpy()[: len(e["pos"])]
    assert (pf == 1).sum() >= 2 and (pf == 2).sum() >= 2
    assert np.nanmax(e["pos"][pf > 0]) < 5.0 / W, np.nanmax(e["pos"][pf > 0])
    assert np.all(res.tracks.quality.to_numpy()[: len(pf)][pf == 1] == "ok")


_PEAK_CHECK = """
import numpy as np
from pipeline.vision.stream import peak_rss_mb, reset_peak_rss
big = np.ones(200_000_000 // 8)  # 200 MB, touched
high = peak_rss_mb()
del big
reset_peak_rss()
low = peak_rss_mb()
assert high is not None and low is not None
assert high - low > 150, (high, low)
small = np.ones(50_000_000 // 8)
assert 40 < peak_rss_mb() - low < 150, (peak_rss_mb(), low)
"""


def test_peak_memory_is_the_trials_own():
    """The peak reported per trial starts afresh with each trial (the folder CLI tracks
    several in one process) and sees what the trial allocated.  Checked in a fresh
    interpreter: in this one, memory freed by earlier tests may serve the allocation
    without raising the resident size."""
    import subprocess
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("the per-trial reset is Linux's /proc/self/clear_refs")
    from pathlib import Path

    run = subprocess.run([sys.executable, "-c", _PEAK_CHECK], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])  # fmt: skip
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("backtrack_s", [1.5, 0.0])
def test_lost_run_is_tracked_back_from_its_end(folder, clips, monkeypatch, backtrack_s):
    """A run of lost frames that ends at a tracked frame is tracked backwards from it
    (the forward pass loses a fish under a blown-out patch and finds it only once the
    whole blob is back): the frames are found again near the truth, flagged until their
    head-template fit recovers them.  Here the forward pass's measurements of frames
    50-59 are dropped just before, so they are lost exactly as after such a passage."""
    import pipeline.vision.tracker as tracker

    run = range(50, 60)
    real = tracker.refind_lost

    def drop_then_refind(tr, path, recs, fps):
        for i in run:
            recs[i] = None
        return real(tr, path, recs, fps)

    monkeypatch.setattr(tracker, "refind_lost", drop_then_refind)
    res = track_video(folder / "dark.mp4", folder / "dark.json",
                      options=VisionOptions(
                          recovery={"refind": {"backtrack_max_s": backtrack_s}}))
    q = res.tracks.quality.to_numpy()[list(run)]
    if backtrack_s == 0:
        assert np.all(q == "lost")
        return
    assert not np.any(q == "lost")
    e = _errors(res.tracks, clips["dark"].truth)
    pos = e["pos"][list(run)]
    assert np.all(pos < 0.01), pos  # the measurement, before any template fit
    assert set(run) <= set(res.summary["refound_lost"])
