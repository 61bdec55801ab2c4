"""Each link's outline in its own frame: the chain a whole-body pose fit poses.

The virtual tank draws one body outline from the nose to J3 whose normals blend
smoothly across J1 and J2 (:func:`pipeline.synth.fish_shape.fish_outline`), and the
caudal fin on L3.  Split at the joints, each link's piece is the body's width profile
over the link, extended past each of its joints by a disc of the local half width
around every centreline point of the blend zone (the union of those discs is rounded
and reaches one half width past the joint).  Every point the renderer draws at
arclength ``s`` lies at the half width ``w(s)/2`` from the centreline point of ``s``,
which is on the axis of the link that ``s`` belongs to, so the union of the posed
pieces covers the drawn outline at any joint angles, and exceeds it only on the
concave side of a bent joint, by ``w/2 (1/cos(phi/2) - 1)`` (0.5 mm at J1 for 0.4 rad).
"""

from __future__ import annotations

import numpy as np

from pipeline.robot.description import RobotDescription, default_robot

#: spacing of the outline's samples along a link, m (between the drawn outline's
#: vertices the profile is straight; the rounded ends need the samples)
_DS = 0.002
#: points on each rounded end
_N_CAP = 24


def _upper_profile(x: np.ndarray, s_lo: float, s_hi: float, half, centres: np.ndarray,
                   radii: np.ndarray) -> np.ndarray:  # fmt: skip
    """Upper edge t(x) of the width profile on [s_lo, s_hi] united with discs."""
    t = np.where((x >= s_lo) & (x <= s_hi), half(np.clip(x, s_lo, s_hi)), 0.0)
    if centres.size:
        d = x[:, None] - centres[None, :]
        disc = np.sqrt(np.clip(radii[None, :] ** 2 - d**2, 0.0, None))
        t = np.maximum(t, disc.max(axis=1))
    return t


def link_outlines(description: RobotDescription | None = None) -> list[np.ndarray]:
    """The outline polygon of each link L0..L3 in its own link frame.

    Parameters
    ----------
    description
        the robot (default: the shipped paper robot).

    Returns
    -------
    list of 4 arrays (k_i, 2)
        closed polygons (last vertex not repeated), counter-clockwise in the world
        (back along the left side, forward along the right); columns ``s`` = distance
        behind the link's front joint (the nose for L0), ``t`` = lateral, left of the
        link's forward axis positive.
        Posed at a link's front joint ``J`` with angle ``theta``, a vertex is
        ``J - s (cos theta, sin theta) + t (-sin theta, cos theta)``.  L0..L2 carry the
        body (nose to J3), L3 the caudal fin.
    """
    from pipeline.synth.fish_shape import width_samples

    desc = description or default_robot()
    shape = desc.fish_shape()
    lengths = np.array([li.length for li in desc.links], float)
    bounds = np.r_[0.0, np.cumsum(lengths[:3])]  # nose, J1, J2, J3 along the arclength
    blend = float(shape.joint_blend)

    s_drawn, half_drawn = width_samples(desc)

    def half(s: np.ndarray) -> np.ndarray:  # the drawn outline: straight between vertices
        return np.interp(s, s_drawn, half_drawn)

    out = []
    for i in range(3):
        a, b = float(bounds[i]), float(bounds[i + 1])
        ends = [b] if i == 0 else [a, b]
        centres = [np.linspace(max(a, e - blend), min(b, e + blend), 31) for e in ends]
        c = np.unique(np.concatenate(centres))
        r = half(c)
        lo = a if i == 0 else a - float(half(np.array([a]))[0])
        hi = b + float(half(np.array([b]))[0])
        x = np.arange(lo, hi, _DS)
        # the rounded ends sampled by angle (a disc's edge is steep in x there)
        caps = [hi - r[-1] * (1 - np.cos(np.linspace(0, 0.5 * np.pi, _N_CAP)))]
        if i > 0:
            caps.append(lo + r[0] * (1 - np.cos(np.linspace(0, 0.5 * np.pi, _N_CAP))))
        inner = s_drawn[(s_drawn > lo) & (s_drawn < hi)]  # the drawn vertices
        x = np.unique(np.concatenate([x, inner, *caps, [lo, hi, a, b]]))
        x = x[(x >= lo) & (x <= hi)]
        t = _upper_profile(x, a, b, half, c, r)
        left = np.c_[x - a, t]
        right = left[::-1] * [1.0, -1.0]
        poly = np.r_[left, right[1:-1]] if t[0] == 0 and t[-1] == 0 else np.r_[left, right]
        out.append(np.ascontiguousarray(poly))
    out.append(np.ascontiguousarray(shape.fin_local()))
    return out


def pose_link_outlines(polys: list[np.ndarray], x0, y0, theta0, phi1, phi2, phi3,
                       description: RobotDescription | None = None
                       ) -> list[np.ndarray]:  # fmt: skip
    """World polygons of :func:`link_outlines` for one pose (head-link CM, heading, joints)."""
    from pipeline.model.kinematics import joint_positions

    desc = description or default_robot()
    kin = joint_positions(x0, y0, theta0, phi1, phi2, phi3, body=desc.body_params())
    fronts = np.r_[kin["nose"][None, :], kin["joints"]]
    world = []
    for i, poly in enumerate(polys):
        th = float(kin["theta"][i])
        fwd = np.array([np.cos(th), np.sin(th)])
        left = np.array([-np.sin(th), np.cos(th)])
        world.append(fronts[i] - poly[:, :1] * fwd + poly[:, 1:2] * left)
    return world
