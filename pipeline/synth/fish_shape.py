"""Top-view outline of the four-link robot fish, in world metres, from its link poses.

The outline's numbers come from the robot's description (:mod:`pipeline.robot`, the
``outline`` key; the shipped paper robot by default): :class:`FishShape` is its drawing
form, and the defaults below are the paper robot's.

The outline follows the kinematic chain of :mod:`pipeline.model.kinematics` exactly (the
renderer's truth is the model's truth): the body centreline runs nose -> J1 along L0,
J1 -> J2 along L1, J2 -> J3 along L2; the caudal fin is a rigid forked plate on L3.

Geometry (documented choices; table 3 gives only lengths)
---------------------------------------------------------
* body width profile ``w(s)`` over the arclength ``s`` from the nose: an elliptical head
  reaching the maximum width (0.10 m) at ``s = 0.12`` m, then a smooth taper to the
  peduncle at J3 (0.022 m);
* at the joints the outline's normals are blended over +-15 mm so that it stays smooth
  and never folds on the concave side;
* caudal fin on L3 (origin J3, axis backwards): a narrow stalk, swept convex leading
  edges to two lobe tips at 0.118 m behind J3 and +-0.075 m lateral, and a concave
  trailing edge with the fork notch 0.074 m behind J3.  The model's fin tip
  (``joint_positions(...)["tip"]``, 0.11 m behind J3 on the axis) lies in the fork, between
  the lobe tips: the silhouette's trailing edge, not a silhouette vertex.
  ``FishShape(fin_style="edge_on")`` instead draws the fin as the thin vertical plate a
  real overhead camera sees edge-on.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from pipeline.model.kinematics import joint_positions
from pipeline.model.params import BodyParams
from pipeline.robot.description import RobotDescription, default_robot


@dataclass(frozen=True)
class FishShape:
    """Width profile and fin geometry of the robot (all metres).

    :meth:`pipeline.robot.RobotDescription.fish_shape` builds it from a description.
    """

    max_width: float = 0.10
    s_max_width: float = 0.12
    peduncle_width: float = 0.022
    taper_power: float = 0.8
    joint_blend: float = 0.015
    fin_stalk: float = 0.02
    fin_stalk_width: float = 0.016
    fin_lobe_s: float = 0.118
    fin_half_span: float = 0.075
    fin_notch_s: float = 0.074
    n_side: int = 26
    n_fin_edge: int = 8
    fin_style: Literal["forked", "edge_on"] = "forked"
    fin_thickness: float = 0.008

    def width(self, s: np.ndarray, s_end: float) -> np.ndarray:
        """Full body width at arclength ``s`` from the nose (``s_end`` = nose to J3)."""
        s = np.asarray(s, float)
        sm = self.s_max_width
        head = self.max_width * np.sqrt(np.clip(1.0 - ((sm - s) / sm) ** 2, 0.0, 1.0))
        x = np.clip((s - sm) / (s_end - sm), 0.0, 1.0)
        taper = (
            self.peduncle_width
            + (self.max_width - self.peduncle_width) * np.cos(0.5 * np.pi * x) ** self.taper_power
        )
        return np.where(s < sm, head, taper)

    def fin_local(self) -> np.ndarray:
        """Fin outline in the L3 frame: (k, 2) of (distance behind J3, lateral left).

        ``fin_style="forked"`` draws the fin as a plate seen in plan (the usual picture);
        ``"edge_on"`` draws a vertical fin as a real overhead camera sees it: a thin
        wedge ``fin_thickness`` wide along L3, reaching the fin tip.
        """
        n = self.n_fin_edge
        if self.fin_style == "edge_on":
            s_ = np.linspace(0.0, self.fin_lobe_s, n)
            y_ = (
                0.5
                * (
                    self.peduncle_width
                    + (self.fin_thickness - self.peduncle_width)
                    * np.clip(s_ / (2 * self.fin_stalk), 0, 1)
                )
                * (1 - 0.6 * (s_ / s_[-1]) ** 3)
            )
            left = np.c_[s_, y_]
            return np.r_[left, left[::-1] * [1.0, -1.0]]  # fmt: skip
        tau = np.linspace(0.0, 1.0, n)
        # leading edge: stalk end -> lobe tip, swept back and convex outward
        lead_s = self.fin_stalk + (self.fin_lobe_s - self.fin_stalk) * tau
        lead_y = self.fin_stalk_width / 2 + (self.fin_half_span - self.fin_stalk_width / 2) * (
            np.sin(0.5 * np.pi * tau) ** 1.6
        )
        # trailing edge: lobe tip -> notch, a concave (lunate) arc
        trail_s = self.fin_lobe_s - (self.fin_lobe_s - self.fin_notch_s) * np.sin(0.5 * np.pi * tau)
        trail_y = self.fin_half_span * (1.0 - tau) ** 1.15
        left = np.r_[
            np.c_[[0.0, self.fin_stalk], [self.peduncle_width / 2, self.fin_stalk_width / 2]],
            np.c_[lead_s[1:], lead_y[1:]],
            np.c_[trail_s[1:-1], trail_y[1:-1]],
        ]
        notch = np.array([[self.fin_notch_s, 0.0]])
        right = left[::-1] * [1.0, -1.0]
        return np.r_[left, notch, right]


def _centreline(
    s: np.ndarray, nose: np.ndarray, joints: np.ndarray, theta: np.ndarray, lengths: np.ndarray,
    blend: float,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Centre points (..., n, 2) and blended heading (..., n) at arclengths ``s`` (n,)."""
    b0 = lengths[0]
    b1 = b0 + lengths[1]
    seg = np.where(s < b0, 0, np.where(s < b1, 1, 2))
    start_s = np.array([0.0, b0, b1])[seg]
    starts = np.concatenate([nose[..., None, :], joints[..., :2, :]], axis=-2)  # nose, J1, J2
    ang = theta[..., :3]
    u = np.stack([np.cos(ang), np.sin(ang)], axis=-1)  # (..., 3, 2)
    pts = starts[..., seg, :] - (s - start_s)[:, None] * u[..., seg, :]
    # heading blended smoothly across each joint (smoothstep over +-blend)
    heading = ang[..., 0:1] + np.zeros_like(s)
    for k, sj in enumerate((b0, b1)):
        x = np.clip((s - (sj - blend)) / (2 * blend), 0.0, 1.0)
        w = x * x * (3 - 2 * x)
        heading = heading + w * (ang[..., k + 1 : k + 2] - ang[..., k : k + 1])
    return pts, heading


@lru_cache(maxsize=16)
def _template(shape: FishShape, body: BodyParams) -> dict[str, np.ndarray]:
    """Pose-independent parts of the outline (arclength samples, widths, fin), cached."""
    lengths = body.arrays()["length"]
    s_end = float(lengths[:3].sum())
    q = np.linspace(0.0, 1.0, shape.n_side)
    s = s_end * (0.55 * q**2 + 0.45 * q)  # denser near the rounded nose
    s = np.unique(np.r_[s, lengths[0], lengths[0] + lengths[1]])
    out = {
        "lengths": lengths,
        "s": s,
        "half": 0.5 * shape.width(s, s_end),
        "head_mask": s <= lengths[0] + 1e-12,
        "spine_mask": (s >= 0.04) & (s <= lengths[0] - 0.02),
        "fin": shape.fin_local(),
    }
    for v in out.values():
        v.setflags(write=False)
    return out


def robot_parts(robot: RobotDescription | dict | None = None, shape: FishShape | None = None,
                body: BodyParams | None = None) -> tuple[FishShape, BodyParams]:  # fmt: skip
    """The outline and link geometry to draw: ``shape``/``body`` where given, else the
    ``robot``'s (default: the shipped paper robot, :func:`pipeline.robot.default_robot`;
    a dict is a description as a folder's render settings record it)."""
    if isinstance(robot, dict):
        robot = RobotDescription.model_validate(robot)
    if shape is None or body is None:
        robot = robot or default_robot()
        shape = shape or robot.fish_shape()
        body = body or robot.body_params()
    return shape, body


def width_samples(robot: RobotDescription | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The arclengths from the nose (m) at which the body outline has its vertices, and
    the half width there: between them the drawn outline is straight (read-only arrays)."""
    shape, body = robot_parts(robot)
    tpl = _template(shape, body)
    return tpl["s"], tpl["half"]


def fish_outline(
    x0, y0, theta0, phi1, phi2, phi3, *, robot: RobotDescription | None = None,
    shape: FishShape | None = None, body: BodyParams | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """World outlines of the robot for poses of any leading shape ``(...)``.

    Parameters
    ----------
    x0, y0, theta0, phi1, phi2, phi3 : array_like
        head-link CM (m), heading and joint angles (rad), broadcast together.
    robot : keyword-only
        the robot's description (default: the shipped paper robot).
    shape, body : keyword-only
        outline geometry and link lengths overriding the ``robot``'s.

    Returns
    -------
    dict of arrays (..., k, 2), closed polygons (last vertex not repeated):
        ``"body"`` nose to J3 (both sides), ``"fin"`` the caudal fin on L3, ``"head"`` the
        part of the body on L0 (nose to J1), ``"spine"`` a narrow strip along the head's
        top (its specular highlight); and ``"joints"`` (..., 3, 2), ``"tip"`` (..., 2),
        ``"cm0"`` (..., 2).
    """
    shape, body = robot_parts(robot, shape, body)
    kin = joint_positions(x0, y0, theta0, phi1, phi2, phi3, body=body)
    tpl = _template(shape, body)
    s, half, lengths = tpl["s"], tpl["half"], tpl["lengths"]
    theta = kin["theta"]
    pts, heading = _centreline(s, kin["nose"], kin["joints"], theta, lengths, shape.joint_blend)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)  # left of forward
    left = pts + half[:, None] * normal
    right = pts - half[:, None] * normal
    body_poly = np.concatenate([left[..., 1:, :], right[..., ::-1, :][..., :-1, :]], axis=-2)
    body_poly = np.concatenate([pts[..., :1, :], body_poly], axis=-2)  # nose vertex once

    head_mask = tpl["head_mask"]
    hl, hr = left[..., head_mask, :], right[..., head_mask, :]
    head_poly = np.concatenate(
        [pts[..., :1, :], hl[..., 1:, :], hr[..., ::-1, :][..., :-1, :]], axis=-2
    )

    sp_mask = tpl["spine_mask"]
    sp_half = 0.32 * half[sp_mask]
    spc, spn = pts[..., sp_mask, :], normal[..., sp_mask, :]
    spine = np.concatenate(
        [spc + sp_half[:, None] * spn, (spc - sp_half[:, None] * spn)[..., ::-1, :]], axis=-2
    )

    fin = tpl["fin"]  # (k, 2) behind J3 / lateral
    th3 = theta[..., 3]
    back = -np.stack([np.cos(th3), np.sin(th3)], axis=-1)[..., None, :]
    lat = np.stack([-np.sin(th3), np.cos(th3)], axis=-1)[..., None, :]
    j3 = kin["joints"][..., 2:3, :]
    fin_poly = j3 + fin[:, 0:1] * back + fin[:, 1:2] * lat
    return {
        "body": body_poly,
        "fin": fin_poly,
        "head": head_poly,
        "spine": spine,
        "joints": kin["joints"],
        "tip": kin["tip"],
        "cm0": kin["cm"][..., 0, :],
    }


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid of closed polygons (..., k, 2) (shoelace formula)."""
    x, y = poly[..., 0], poly[..., 1]
    xn, yn = np.roll(x, -1, axis=-1), np.roll(y, -1, axis=-1)
    cr = x * yn - xn * y
    a = cr.sum(axis=-1) / 2
    cx = ((x + xn) * cr).sum(axis=-1) / (6 * a)
    cy = ((y + yn) * cr).sum(axis=-1) / (6 * a)
    return np.stack([cx, cy], axis=-1)


def polygon_area(poly: np.ndarray) -> np.ndarray:
    """Unsigned area of closed polygons (..., k, 2)."""
    x, y = poly[..., 0], poly[..., 1]
    return 0.5 * np.abs((x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y).sum(axis=-1))
