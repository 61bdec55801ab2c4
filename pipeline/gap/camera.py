"""The lens-error candidate: ``camera_distortion`` on the measurement side.

The sidecar gives the *assumed* lens (what the tracker undistorted with); the candidate's
hypothesis is that the true lens differs by the virtual tank's reference lens error
scaled by ``size`` (either sign).  The model is simulated unchanged and its positions
mapped world -> raw pixels (true lens) -> world (assumed lens), as the pipeline would
measure them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.gap.candidates import PhysicsCandidate
from pipeline.gap.library import register_candidate
from pipeline.identification.experiment import Experiment
from pipeline.model.effects import CameraDistortion
from pipeline.model.extensions import ModelExtension


def _camera_models(calibration: dict, tank_size_m: Sequence[float], dist_shift: np.ndarray):
    """(true, assumed) :class:`pipeline.camera.CameraModel` for a hypothesised lens error.

    The sidecar gives the *assumed* lens (what the tracker undistorted with); the
    hypothesis is that the true lens is ``sidecar dist - dist_shift``.  Built from the
    tank corners when the sidecar has them (the homography then follows the lens),
    else from the sidecar homography (defined on undistorted pixels).
    """
    from pipeline.camera import CameraModel

    K = calibration.get("camera_matrix")
    if K is None:
        return None
    K = np.asarray(K, float)
    d = np.zeros(5)
    if calibration.get("dist_coeffs") is not None:
        dc = np.asarray(calibration["dist_coeffs"], float)
        d = np.zeros(max(5, dc.size))
        d[: dc.size] = dc
    d_true = d.copy()
    d_true[:2] -= dist_shift
    kw = {"camera_matrix": K, "swim_depth_m": float(calibration.get("swim_depth_m") or 0.0),
          "tank_size_m": tank_size_m}
    if calibration.get("tank_corners_px") is not None:
        c = np.asarray(calibration["tank_corners_px"], float)
        return (CameraModel.from_corners(c, dist_coeffs=d_true, **kw),
                CameraModel.from_corners(c, dist_coeffs=d, **kw))
    H = np.asarray(calibration["homography"], float)
    return CameraModel(H, dist_coeffs=d_true, **kw), CameraModel(H, dist_coeffs=d, **kw)


@register_candidate
class CameraCandidate(PhysicsCandidate):
    """``camera_distortion``: the model's outputs seen through a wrong lens calibration."""

    name = "camera_distortion"
    description = CameraDistortion.description

    @classmethod
    def extensions(cls, exp: Experiment, effect: str, size: float) -> list[ModelExtension]:
        return []  # the dynamics are the base model's

    @classmethod
    def observe(cls, exp: Experiment, out: dict[str, np.ndarray], effect: str,
                size: float) -> None:
        """Positions through the hypothesised lens error; the velocity gets the gradient of
        the position change only (a re-differentiated track would attenuate the tail beat
        by ~3 % at 30 fps, so size -> 0 would differ from the base model)."""
        if size == 0.0:
            return
        ref = CameraDistortion.reference
        shift = size * np.array([ref["delta_k1"], ref["delta_k2"]])
        cams = _camera_models(exp.extra["calibration"],
                              exp.extra.get("tank_size_m", DEFAULT_TANK_SIZE_M), shift)
        if cams is None:
            return
        true_cam, assumed = cams
        xy = np.c_[out["x0"], out["y0"]]
        ok = np.all(np.isfinite(xy), axis=1)
        obs = xy.copy()
        if ok.any():
            obs[ok] = assumed.pixel_to_world(true_cam.world_to_pixel(xy[ok]))
        dx, dy = obs[:, 0] - xy[:, 0], obs[:, 1] - xy[:, 1]
        out["x0"], out["y0"] = obs[:, 0], obs[:, 1]
        out["vx"] = out["vx"] + np.gradient(dx, exp.t)
        out["vy"] = out["vy"] + np.gradient(dy, exp.t)
        out["v"] = np.hypot(out["vx"], out["vy"])

    def physical(self, size: float) -> dict[str, float]:
        """The lens error at ``size`` (either sign: no effect instance is built)."""
        return {k: size * v for k, v in CameraDistortion.reference.items()}
