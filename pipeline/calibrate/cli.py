"""Command line of :mod:`pipeline.calibrate`: write the sidecar and the overlay PNG (also
when refusing)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from pipeline.calibrate.detect import detect_corners, median_frame
from pipeline.contract import DEFAULT_TANK_SIZE_M, Sidecar, save_sidecar
from pipeline.io import PipelineError, atomic_write_bytes


def overlay(image: np.ndarray, corners: np.ndarray | None, *, status: str = "",
            refused: bool = False, sides: dict | None = None,
            roi: Sequence[int] | None = None) -> np.ndarray:  # fmt: skip
    """The frame with what calibration found, to check it by eye.

    The corners' quadrilateral (red when accepted, orange when refused) with the corners
    labelled in contract order, the waterline found on each side (cyan), the ``--roi``
    searched (white), drawn at a size that reads at any resolution; above the frame a
    banner with ``status`` (the confidence, or why it refuses).
    """
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    h, w = out.shape[:2]
    k = max(1.0, min(h, w) / 540)  # drawing scale: 1 at 540 px
    lw = max(1, int(round(2 * k)))
    colour = (0, 140, 255) if refused else (0, 0, 255)
    if roi is not None:
        x, y, rw, rh = (int(v) for v in roi)
        cv2.rectangle(out, (x, y), (x + rw - 1, y + rh - 1), (255, 255, 255), lw, cv2.LINE_AA)
    for info in (sides or {}).values():
        pts = np.asarray(info.get("points", []), float)
        if len(pts) > 1 and np.isfinite(pts).all():
            cv2.polylines(out, [np.round(pts).astype(np.int32).reshape(-1, 1, 2)], False,
                          (255, 255, 0), max(1, lw // 2), cv2.LINE_AA)  # fmt: skip
    font = cv2.FONT_HERSHEY_SIMPLEX
    if corners is not None:
        pts = np.round(corners).astype(np.int32)
        cv2.polylines(out, [pts.reshape(-1, 1, 2)], True, colour, lw, cv2.LINE_AA)
        centre = corners.mean(axis=0)
        for i, (u, v) in enumerate(corners):
            label = ["(0,0)", "(L,0)", "(L,W)", "(0,W)"][i]
            cv2.circle(out, (int(round(u)), int(round(v))), int(4 * k), (0, 255, 255), -1)
            (tw, th), _ = cv2.getTextSize(label, font, 0.7 * k, lw)
            d = centre - (u, v)
            d = d / (np.hypot(*d) + 1e-9)  # labels inside the quadrilateral
            lu = int(np.clip(u + d[0] * 14 * k - (tw if d[0] < 0 else 0), 2, w - tw - 2))
            lv = int(np.clip(v + d[1] * 14 * k + (th if d[1] > 0 else 0), th + 2, h - 2))
            cv2.putText(out, label, (lu, lv), font, 0.7 * k, (0, 0, 0), lw + 2, cv2.LINE_AA)
            cv2.putText(out, label, (lu, lv), font, 0.7 * k, (0, 255, 255), lw, cv2.LINE_AA)
    if status:
        band = _banner(w, ("REFUSED: " if refused else "") + status,
                       colour if refused else (80, 220, 80), k)  # fmt: skip
        out = np.vstack([band, out])
    return out


def _banner(w: int, text: str, colour: tuple, k: float) -> np.ndarray:
    """Word-wrapped text on a dark band ``w`` px wide (set above the frame)."""
    font, scale, lw = cv2.FONT_HERSHEY_SIMPLEX, 0.55 * k, max(1, int(round(1.2 * k)))
    lines, cur = [], ""
    for word in text.split():
        trial = f"{cur} {word}".strip()
        if cur and cv2.getTextSize(trial, font, scale, lw)[0][0] > w - 16:
            lines.append(cur)
            cur = word
        else:
            cur = trial
    lines.append(cur)
    step = int(cv2.getTextSize("Ag", font, scale, lw)[0][1] * 1.8)
    band = np.full((step * len(lines) + step // 2, w, 3), 25, np.uint8)
    for i, ln in enumerate(lines):
        cv2.putText(band, ln, (8, step * (i + 1)), font, scale, colour, lw, cv2.LINE_AA)
    return band


def _load_camera(path: Path) -> dict:
    """camera_matrix and dist_coeffs from a JSON file: an OpenCV calibration (top-level
    keys) or a sidecar (under ``calibration``)."""
    import json

    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PipelineError(f"--camera {path}: not readable JSON ({exc}); give the OpenCV "
                            "calibration file") from exc
    src = obj.get("calibration", obj) if isinstance(obj, dict) else {}
    if "camera_matrix" not in src:
        raise PipelineError(f"--camera {path}: key 'camera_matrix' missing; give the OpenCV "
                            "calibration (camera_matrix, dist_coeffs)")
    return {"camera_matrix": src["camera_matrix"], "dist_coeffs": src.get("dist_coeffs")}


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: propose the corners of one video, write its sidecar and overlay.

    Returns the exit status: 0 written, 2 on bad input or an ambiguous proposal (one line
    on stderr naming the video and what to do; nothing written unless ``--force``).
    """
    ap = argparse.ArgumentParser(prog="python -m pipeline.calibrate",
                                 description=sys.modules["pipeline.calibrate"].__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("video")
    ap.add_argument("--joint", required=True, choices=["JN1", "JN2", "JN3", "JN4"])
    ap.add_argument("--omega", type=float, required=True, help="CPG omega set on the robot")
    ap.add_argument("--xi", type=float, required=True, help="CPG phase lag, degrees")
    ap.add_argument("--ks", type=float, default=None,
                    help="one spring's Ks, g*mm/deg (omit for the rigid JN4)")
    ap.add_argument("--tank", type=float, nargs=2, default=DEFAULT_TANK_SIZE_M, metavar=("L", "W"),
                    help="tank length and width, m (checks the corners' aspect ratio)")
    ap.add_argument("--camera", default=None,
                    help="JSON file with camera_matrix and dist_coeffs (OpenCV calibration, "
                         "or a sidecar holding them); strongly recommended")
    ap.add_argument("--swim-depth", type=float, default=0.0, help="m below the waterline")
    ap.add_argument("--out", default=None, help="sidecar path (default: beside the video)")
    ap.add_argument("--force", action="store_true",
                    help="write the best proposal even when it is ambiguous")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an existing sidecar (refused by default)")
    ap.add_argument("--roi", type=int, nargs=4, default=None, metavar=("X", "Y", "W", "H"),
                    help="search only this rectangle of the frame (px): one arena of several")
    args = ap.parse_args(argv)
    video = Path(args.video)
    out = Path(args.out) if args.out else video.with_suffix(".json")
    rejected = out.with_suffix(".corners.rejected.png")
    frame = None
    try:
        if out.exists() and not args.overwrite:
            raise PipelineError(f"{out} exists; pass --overwrite to replace it or --out "
                                "to write elsewhere")
        cam = _load_camera(Path(args.camera)) if args.camera else None
        frame = median_frame(video)
        corners, frac, info = _detect_cli(frame, cam, args.tank, args.roi, rejected)
        if info["ambiguous"] and not args.force:
            _write_png(rejected, overlay(frame, corners, status=info["why"], refused=True,
                                         sides=info["sides"], roi=args.roi))  # fmt: skip
            raise PipelineError(f"the tank corners are ambiguous ({info['why']}); check "
                                f"{rejected} and give calibration.tank_corners_px by hand "
                                "(or --force to write the best guess)")
        cal = {"tank_corners_px": corners.round(2).tolist(), "swim_depth_m": args.swim_depth}
        if cam:
            cal["camera_matrix"] = cam["camera_matrix"]
            cal["dist_coeffs"] = cam["dist_coeffs"]
        side = Sidecar.model_validate({
            "trial_id": video.stem, "joint": args.joint, "ks_gmm_per_deg": args.ks,
            "omega": args.omega, "xi_deg": args.xi, "calibration": cal,
            "tank_size_m": list(args.tank)})
        save_sidecar(side, out)
        rejected.unlink(missing_ok=True)  # an earlier refusal's picture no longer applies
        note = " AMBIGUOUS (--force): " + info["why"] if info["ambiguous"] else ""
        _write_png(out.with_suffix(".corners.png"), overlay(
            frame, corners, status=f"confidence {info['confidence']:.2f}{note}",
            sides=info["sides"], roi=args.roi))  # fmt: skip
    except (PipelineError, ValueError, KeyError, OSError) as exc:
        print(f"error: {video}: {exc}", file=sys.stderr)
        return 2
    note = " AMBIGUOUS (--force)" if info["ambiguous"] else ""
    print(f"wrote {out} (confidence {info['confidence']:.2f}{note}; tank covers "
          f"{100 * frac:.0f} % of the {'ROI' if args.roi else 'frame'}); check "
          f"{out.with_suffix('.corners.png')}")
    return 0


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, png = cv2.imencode(".png", img)
    if ok:
        atomic_write_bytes(path, png.tobytes())


def _detect_cli(frame: np.ndarray, cam: dict | None, tank: Sequence[float],
                roi: Sequence[int] | None, rejected: Path) -> tuple[np.ndarray, float, dict]:
    """:func:`detect_corners` on the frame (or its ``roi``), corners in frame pixels.

    When detection itself fails, the frame (with the ROI) and the reason go to
    ``rejected`` before the one-line error: there is always a picture to check.
    """
    K = np.asarray(cam["camera_matrix"], float) if cam else None
    dist = np.asarray(cam["dist_coeffs"], float) if cam and cam["dist_coeffs"] else None
    img, off = frame, np.zeros(2)
    if roi is not None:
        x, y, w, h = (int(v) for v in roi)
        if w < 32 or h < 32 or x < 0 or y < 0 or x + w > frame.shape[1] or y + h > frame.shape[0]:
            raise PipelineError(f"--roi {x} {y} {w} {h} is not a rectangle of at least 32 x 32 "
                                f"px inside the {frame.shape[1]} x {frame.shape[0]} frame")
        img, off = frame[y : y + h, x : x + w], np.array([x, y], float)
        if K is not None:  # the crop moves the principal point
            K = K.copy()
            K[:2, 2] -= off
    try:
        corners, frac, info = detect_corners(img, camera_matrix=K, dist_coeffs=dist,
                                             tank_size_m=tank)  # fmt: skip
    except (PipelineError, ValueError, IndexError, np.linalg.LinAlgError) as exc:
        why = str(exc) if isinstance(exc, PipelineError) else (
            f"corner detection failed on this frame ({type(exc).__name__}: {exc}); give "
            "calibration.tank_corners_px by hand")  # fmt: skip
        _write_png(rejected, overlay(frame, None, status=why, refused=True, roi=roi))
        raise PipelineError(f"{why} (frame: {rejected})") from None
    for v in info["sides"].values():
        v["points"] = np.asarray(v["points"], float) + off
    return corners + off, frac, info
