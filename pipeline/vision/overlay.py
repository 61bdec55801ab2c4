"""Drawing tracking results on the video's frames, to check a track by eye.

:func:`draw_overlay` draws one frame's tracker overlay (outline, head axis, CM, fin tip:
what ``python -m pipeline.vision --overlays`` writes).  The command line draws any tracks
table of the contract (the vision stage's or an importer's) on its video::

    python -m pipeline.vision.overlay VIDEO TRACKS.csv [--sidecar X.json] \\
        [--out SHEET.png] [--frames 12] [--mp4 OUT.mp4]

and writes a contact sheet: ``--frames`` frames spread over the trial, each with the CM
(red), the heading (yellow line from the CM forward), the fin tip (magenta, joined to the
CM), and the frame number, time and quality flag (green ``ok``, orange a flagged frame,
grey ``lost``).  ``--mp4`` also writes the whole video with the same drawing (OpenCV's
``mp4v``).  Positions come from the table's pixel columns (``u0, v0, ut, vt``) when it has
them, else from ``x0, y0`` / ``xt, yt`` through the sidecar's calibration.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

_SHIFT = 4  # sub-pixel drawing: 1/16 px


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]) * (1 << _SHIFT))), int(round(float(p[1]) * (1 << _SHIFT)))


def draw_overlay(
    frame: np.ndarray, overlay: dict[str, Any] | None, *, zoom_box: int | None = None
) -> np.ndarray:
    """Outline (green), head axis nose -> CM (yellow), CM (red), fin tip (magenta).

    Parameters
    ----------
    frame
        (H, W, 3) uint8 BGR frame at the video's resolution.
    overlay
        one entry of :attr:`pipeline.vision.tracker.TrackResult.overlays` (None: the frame
        is returned unchanged, as a copy).
    zoom_box : keyword-only
        crop a square of this many px around the CM and enlarge it 4x (None: full frame).

    Returns
    -------
    numpy.ndarray
        a new BGR image.
    """
    img = frame.copy()
    if overlay is None:
        return img
    s = float(overlay.get("scale", 1))
    c = overlay["contour"] * s
    if len(c):
        q = np.round((c + (s - 1) / 2) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [q], True, (0, 255, 0), 1, cv2.LINE_AA, _SHIFT)
    cm = np.asarray(overlay["cm"], float) * s
    nose = np.asarray(overlay["nose"], float) * s
    cv2.line(img, _pt(nose), _pt(cm), (0, 255, 255), 1, cv2.LINE_AA, _SHIFT)
    cv2.circle(img, _pt(cm), 3 << _SHIFT, (0, 0, 255), 1, cv2.LINE_AA, _SHIFT)
    if overlay.get("tip") is not None:
        tip = np.asarray(overlay["tip"], float) * s
        cv2.circle(img, _pt(tip), 3 << _SHIFT, (255, 0, 255), 1, cv2.LINE_AA, _SHIFT)
    if zoom_box:
        h, w = img.shape[:2]
        r = zoom_box // 2
        x0 = int(np.clip(cm[0] - r, 0, max(0, w - zoom_box)))
        y0 = int(np.clip(cm[1] - r, 0, max(0, h - zoom_box)))
        crop = img[y0 : y0 + zoom_box, x0 : x0 + zoom_box]
        img = cv2.resize(crop, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST)
    return img


def read_frames(video_path: str | os.PathLike,
                indices: Sequence[int]) -> dict[int, np.ndarray]:  # fmt: skip
    """Decode the frames ``indices`` of a video (one sequential pass: exact, never seeks)."""
    want = sorted({int(i) for i in indices})
    out: dict[int, np.ndarray] = {}
    if not want:
        return out
    cap = cv2.VideoCapture(str(video_path))
    try:
        i = 0
        while i <= want[-1]:
            ok, frame = cap.read()
            if not ok:
                break
            if i in want:
                out[i] = frame
            i += 1
    finally:
        cap.release()
    return out


# ======================================================================================
# tracks table on the video
# ======================================================================================

_COLOURS = {"ok": (60, 200, 60), "lost": (160, 160, 160)}  # BGR; other flags orange
_FLAGGED = (0, 150, 255)


def track_pixels(tracks: pd.DataFrame, cam: Any, *, axis_m: float | None = None,
                 body: Any = None) -> dict:
    """Pixel positions to draw, per row of a tracks table: ``cm``, ``ahead`` (a point on
    the heading), ``tip`` (n, 2) raw pixels, NaN where unknown, and ``chain`` (n, 5, 2)
    the fitted joint chain (:func:`chain_pixels`; ``body``: the robot's
    :class:`~pipeline.model.params.BodyParams`, default the paper's).

    ``axis_m`` is the heading line's length in the world; default half the median CM to
    fin-tip distance (the body's rear half), or 0.1 m without tips.
    """
    def world(xc: str, yc: str) -> np.ndarray:
        xy = tracks[[xc, yc]].to_numpy(float) if {xc, yc} <= set(tracks) else None
        out = np.full((len(tracks), 2), np.nan)
        if xy is None:
            return out
        ok = np.isfinite(xy).all(axis=1)
        if ok.any():
            out[ok] = cam.world_to_pixel(xy[ok])
        return out

    def pixels(uc: str, vc: str, xc: str, yc: str) -> np.ndarray:
        if {uc, vc} <= set(tracks):
            return tracks[[uc, vc]].to_numpy(float)
        return world(xc, yc)

    xy = tracks[["x0", "y0"]].to_numpy(float)
    if axis_m is None:
        d = np.hypot(*(xy - tracks[["xt", "yt"]].to_numpy(float)).T)
        d = d[np.isfinite(d)]
        axis_m = 0.5 * float(np.median(d)) if d.size else 0.1
    th = tracks["theta0"].to_numpy(float)
    ahead_xy = xy + axis_m * np.c_[np.cos(th), np.sin(th)]
    ahead = np.full((len(tracks), 2), np.nan)
    ok = np.isfinite(ahead_xy).all(axis=1)
    if ok.any():
        ahead[ok] = cam.world_to_pixel(ahead_xy[ok])
    cm = pixels("u0", "v0", "x0", "y0")
    if {"u0", "v0"} <= set(tracks):  # the heading line starts at the drawn CM
        ahead = ahead - world("x0", "y0") + cm
    return {"cm": cm, "ahead": ahead, "tip": pixels("ut", "vt", "xt", "yt"),
            "chain": chain_pixels(tracks, cam, body)}


def chain_pixels(tracks: pd.DataFrame, cam: Any, body: Any = None) -> np.ndarray:
    """(n, 5, 2) pixels of the fitted joint chain per row -- nose, J1, J2, J3, fin tip --
    from x0, y0, theta0 and the whole-body fit's phi1..phi3 (NaN where a row has none,
    or the table has no joint angles: another tracker's file)."""
    from pipeline.model.kinematics import joint_positions

    out = np.full((len(tracks), 5, 2), np.nan)
    cols = ["x0", "y0", "theta0", "phi1", "phi2", "phi3"]
    if not set(cols) <= set(tracks):
        return out
    v = tracks[cols].to_numpy(float)
    ok = np.isfinite(v).all(axis=1)
    if not ok.any():
        return out
    kin = joint_positions(*v[ok].T, body=body)
    pts = np.concatenate([kin["nose"][:, None], kin["joints"], kin["tip"][:, None]], axis=1)
    out[ok] = cam.world_to_pixel(pts.reshape(-1, 2)).reshape(-1, 5, 2)
    return out


def draw_track(frame: np.ndarray, pts: dict, i: int, caption: str, quality: str) -> np.ndarray:
    """One frame with row ``i`` of :func:`track_pixels` drawn and a caption bar on top."""
    img = frame.copy()
    h, w = img.shape[:2]
    lw = max(1, round(min(h, w) / 400))
    cm, ahead, tip = pts["cm"][i], pts["ahead"][i], pts["tip"][i]
    colour = _COLOURS.get(quality, _FLAGGED)
    if np.isfinite(cm).all():
        if np.isfinite(tip).all():
            cv2.line(img, _pt(cm), _pt(tip), (255, 0, 255), lw, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, _pt(tip), (3 * lw) << _SHIFT, (255, 0, 255), -1, cv2.LINE_AA, _SHIFT)
        if np.isfinite(ahead).all():
            cv2.arrowedLine(img, _pt(cm), _pt(ahead), (0, 255, 255), lw + 1, cv2.LINE_AA,
                            _SHIFT, 0.25)  # fmt: skip
        cv2.circle(img, _pt(cm), (4 * lw) << _SHIFT, (0, 0, 255), lw, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, _pt(cm), (9 * lw) << _SHIFT, colour, lw, cv2.LINE_AA, _SHIFT)
    chain = pts.get("chain")
    if chain is not None and np.isfinite(chain[i]).all():
        # the whole-body fit's chain: nose - J1 - J2 - J3 - fin tip, joints as dots
        poly = np.round(chain[i] * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [poly], False, (255, 255, 0), lw, cv2.LINE_AA, _SHIFT)
        for j in chain[i][1:4]:
            cv2.circle(img, _pt(j), (2 * lw) << _SHIFT, (255, 255, 0), -1, cv2.LINE_AA, _SHIFT)
    bar = max(18, h // 22)
    if np.isfinite(cm).all():
        _inset(img, frame.shape, cm, tip, top=bar + 4, colour=colour)
    cv2.rectangle(img, (0, 0), (w - 1, bar), (0, 0, 0), -1)
    cv2.putText(img, caption, (6, int(bar * 0.75)), cv2.FONT_HERSHEY_SIMPLEX, bar / 30,
                colour, max(1, bar // 16), cv2.LINE_AA)  # fmt: skip
    return img


def _inset(img: np.ndarray, shape: tuple, cm: np.ndarray, tip: np.ndarray, *, top: int,
           colour: tuple) -> None:  # fmt: skip
    """Paste an enlarged crop around the CM into the image corner farthest from it, so
    that the pose stays readable on a sheet of small tiles."""
    h, w = shape[:2]
    body = float(np.hypot(*(tip - cm))) if np.isfinite(tip).all() else 0.0
    half = int(np.clip(1.6 * body, 24, min(h, w) / 4))
    side = int(min(h, w) * 0.42)
    x0 = int(np.clip(cm[0] - half, 0, max(0, w - 2 * half)))
    y0 = int(np.clip(cm[1] - half, 0, max(0, h - 2 * half)))
    crop = img[y0 : y0 + 2 * half, x0 : x0 + 2 * half]
    if crop.size == 0:
        return
    zoom = cv2.resize(crop, (side, side), interpolation=cv2.INTER_LINEAR)
    cv2.rectangle(zoom, (0, 0), (side - 1, side - 1), colour, max(2, side // 90))
    right = cm[0] < w / 2
    bottom = cm[1] < (h + top) / 2
    u = w - side - 4 if right else 4
    v = h - side - 4 if bottom else top
    img[v : v + side, u : u + side] = zoom


def contact_sheet(images: Sequence[np.ndarray], *, cols: int = 4,
                  tile_width: int = 480) -> np.ndarray:  # fmt: skip
    """Tiles of the same size in a grid, ``cols`` wide, each ``tile_width`` px wide."""
    if not images:
        raise ValueError("no images")
    h, w = images[0].shape[:2]
    tw = min(tile_width, w)
    th = max(1, round(h * tw / w))
    cols = max(1, min(cols, len(images)))
    rows = -(-len(images) // cols)
    sheet = np.full((rows * th + (rows - 1) * 4, cols * tw + (cols - 1) * 4, 3), 40, np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, cols)
        tile = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
        sheet[r * (th + 4) : r * (th + 4) + th, c * (tw + 4) : c * (tw + 4) + tw] = tile
    return sheet


def _caption(tracks: pd.DataFrame, i: int, frame: int) -> tuple[str, str]:
    q = str(tracks["quality"].iloc[i]) if "quality" in tracks else "?"
    t = float(tracks["t"].iloc[i]) if "t" in tracks else float("nan")
    return f"frame {frame}  t {t:.2f} s  {q}", q


def _frame_numbers(tracks: pd.DataFrame) -> np.ndarray:
    if "frame" in tracks:
        return tracks["frame"].to_numpy().astype(int)
    return np.arange(len(tracks))


def _write_mp4(video: Path, out: Path, tracks: pd.DataFrame, pts: dict) -> int:
    """The whole video with the track drawn, written atomically; frames written."""
    frames = _frame_numbers(tracks)
    row_of = {int(f): i for i, f in enumerate(frames)}
    cap = cv2.VideoCapture(str(video))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    fd, tmp = tempfile.mkstemp(suffix=".mp4", dir=out.parent)
    os.close(fd)
    writer = None
    n = 0
    try:
        k = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if writer is None:
                h, w = img.shape[:2]
                writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
            if k in row_of:
                cap_text, q = _caption(tracks, row_of[k], k)
                img = draw_track(img, pts, row_of[k], cap_text, q)
            writer.write(img)
            n += 1
            k += 1
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    if n == 0:
        os.unlink(tmp)
        return 0
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide the video from others
    os.replace(tmp, out)
    return n


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.vision.overlay",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("video", help="the trial's video")
    ap.add_argument("tracks", help="its tracks CSV (results/tracks/<trial_id>.csv or an import)")
    ap.add_argument("--sidecar", default=None,
                    help="the trial's sidecar (default: <video stem>.json beside the video)")
    ap.add_argument("--out", default=None,
                    help="contact sheet PNG (default: <tracks stem>.sheet.png beside the tracks)")
    ap.add_argument("--frames", type=int, default=12, help="frames on the sheet (default 12)")
    ap.add_argument("--cols", type=int, default=4, help="sheet columns (default 4)")
    ap.add_argument("--mp4", default=None, help="also write the whole video with the track drawn")
    ap.add_argument("--axis", type=float, default=None,
                    help="heading line length, m (default: half the CM to fin-tip distance)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: draw a tracks table on its video; 0 written, 2 bad input."""
    from pipeline.camera import CameraModel
    from pipeline.contract import load_sidecar
    from pipeline.io import PipelineError, atomic_write_bytes, read_csv
    from pipeline.robot import RobotDescription, robot_for_sidecar

    args = build_parser().parse_args(argv)
    video, tracks_path = Path(args.video), Path(args.tracks)
    out = Path(args.out) if args.out else tracks_path.with_suffix(".sheet.png")
    try:
        if args.frames < 1:
            raise PipelineError(f"--frames {args.frames}: give at least 1")
        side_path = Path(args.sidecar) if args.sidecar else video.with_suffix(".json")
        sidecar = load_sidecar(side_path, check_stem=False)
        cam = CameraModel.from_sidecar(sidecar)
        robot = robot_for_sidecar(side_path, sidecar)
        body = robot.body_params() if isinstance(robot, RobotDescription) else None
        if not tracks_path.is_file():
            raise PipelineError(f"{tracks_path}: file not found; give the trial's tracks CSV")
        tracks = read_csv(tracks_path)
        missing = [c for c in ("x0", "y0", "theta0", "xt", "yt") if c not in tracks]
        if missing or tracks.empty:
            raise PipelineError(f"{tracks_path}: not a tracks table (missing "
                                f"{', '.join(missing) or 'rows'}); give a tracks CSV")
        pts = track_pixels(tracks, cam, axis_m=args.axis, body=body)
        frames = _frame_numbers(tracks)
        rows = np.unique(np.linspace(0, len(tracks) - 1, args.frames).round().astype(int))
        imgs = read_frames(video, [int(frames[r]) for r in rows])
        if not imgs:
            raise PipelineError(f"{video}: no frame could be decoded; check the video")
        tiles = []
        for r in rows:
            if int(frames[r]) in imgs:
                text, q = _caption(tracks, r, int(frames[r]))
                tiles.append(draw_track(imgs[int(frames[r])], pts, r, text, q))
        ok, png = cv2.imencode(".png", contact_sheet(tiles, cols=args.cols))
        if not ok:
            raise PipelineError(f"{out}: PNG encoding failed")
        atomic_write_bytes(out, png.tobytes())
        msg = f"wrote {out} ({len(tiles)} frames of {len(tracks)})"
        if args.mp4:
            n = _write_mp4(video, Path(args.mp4), tracks, pts)
            msg += f" and {args.mp4} ({n} frames)"
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(msg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
