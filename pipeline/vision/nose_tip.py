"""The nose's place on the head axis, from the soft-mask samples pooled over a trial.

The tracked point (the head-link centre of mass) is placed a fixed distance behind the
nose, so the nose's distance from the head-window centroid sets the tracks' along-body
position.  Each frame gives the soft-mask samples (s, t, alpha) around the front end of
its head window, in its head frame (s forward from the window centroid, t across);
pooling frames with random sub-pixel positions samples the blurred nose densely.

* :func:`nose_offset` -- the 0.5 crossing of the pooled on-axis profile: cheap, a little
  inside the tip (the tracker's running estimate, which only places J1 for the fin).
* :func:`nose_tip` -- the trial's calibration: the tip of a blurred outline fitted to
  the pooled samples, where the outline's half-width goes to zero.

The image of the nose is its outline blurred (optics, pixel footprint, the motion over
the exposure, the codec, and the frame-to-frame jitter of the pooled head frames).  The
0.5 level of a blurred convex tip lies inside the tip, by an amount set by the blur and
by the tip's shape: a wedge of half-angle beta moves it by ~0.67 sigma / tan(beta).
At a few millimetres per pixel the shape of the front pixel or two cannot be told from
the tip's position, so the fitted outline is the robot description's nose (widened by
a fitted factor) when that explains the samples at least as well as a free power-law
tip ``c (s_tip - s)^p``; otherwise, or without a described outline, the free tip.  The
blur widths (along and across the axis) are fitted on the samples, from the edge ramps;
nothing comes from the renderer (docs/decisions/vision-nose-tip.md).

    alpha(s, t) = b + A * [1{|t - t0| < h(s_tip - s)} * G(sigma_s, sigma_t)](s, t)
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares
from scipy.special import ndtr

#: the fitted samples: from this many pixels behind the 0.5 crossing ...
TIP_FIT_BACK_PX = 6.0
#: ... to this many pixels in front of it
TIP_FIT_FRONT_PX = 3.0
#: the fitted tip lies within this of the 0.5 crossing, px (else the fit is refused)
TIP_FIT_MAX_SHIFT_PX = 2.0
#: the described nose is kept unless its fit's rms misfit exceeds the free tip's by this
#: factor (the samples then contradict the description: a nose of another shape)
DESCRIBED_MISFIT_RATIO = 2.0
#: largest blur width (sigma, along or across) the fit accepts, px
TIP_FIT_MAX_BLUR_PX = 4.0


def _edge_crossing(s: np.ndarray, a: np.ndarray, bw: float) -> float:
    """First 0.5 crossing, going forward from inside, of the binned alpha profile along s.

    The per-bin median (not mean) keeps a few frames with something in front of the
    nose (glare, a distractor) from moving the pooled edge.
    """
    if s.size < 8:
        return float("nan")
    order = np.argsort(s)
    s, a = s[order], a[order]
    lo = float(s[0])
    k = ((s - lo) / bw).astype(int)
    starts = np.flatnonzero(np.r_[True, np.diff(k) > 0])
    if starts.size < 4:
        return float("nan")
    segs = np.split(a, starts[1:])
    counts = np.array([seg.size for seg in segs])
    prof = np.array([np.median(seg) for seg in segs])
    c = lo + (k[starts] + 0.5) * bw
    # sparse bins (the few samples far behind the nose's usual place: frames with a
    # short window, the fin in view) are noise: a lone low-alpha sample there would
    # be taken for the edge; keep the well-sampled part of the profile only
    dense = counts >= max(2, 0.1 * counts.max())
    prof, c = prof[dense], c[dense]
    if prof.size < 4:
        return float("nan")
    if prof.size >= 3:
        prof = np.convolve(np.r_[prof[0], prof, prof[-1]], np.ones(3) / 3, mode="valid")
    inside = np.flatnonzero(prof >= 0.5)
    if inside.size == 0:
        return float("nan")
    first = int(inside[0])
    out = np.flatnonzero(prof[first:] < 0.5)
    if out.size == 0:
        return float("nan")
    j = first + int(out[0]) - 1
    f = (prof[j] - 0.5) / max(prof[j] - prof[j + 1], 1e-9)
    return float(c[j] + f * (c[j + 1] - c[j]))


def _binned_2d(s: np.ndarray, t: np.ndarray, a: np.ndarray, bw: float, min_count: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Per-bin median alpha on a (s, t) grid of ``bw`` bins, with the bins' mean s, t
    and counts; bins with fewer than ``min_count`` samples are dropped."""
    si = np.floor(s / bw).astype(np.int64)
    ti = np.floor(t / bw).astype(np.int64)
    key = (si - si.min()) * (int(ti.max() - ti.min()) + 1) + (ti - ti.min())
    order = np.argsort(key, kind="stable")
    k, av, ss, tt = key[order], a[order], s[order], t[order]
    starts = np.flatnonzero(np.r_[True, np.diff(k) > 0])
    cnt = np.diff(np.r_[starts, k.size])
    med = np.array([np.median(x) for x in np.split(av, starts[1:])])
    sm = np.add.reduceat(ss, starts) / cnt
    tm = np.add.reduceat(tt, starts) / cnt
    keep = cnt >= min_count
    return sm[keep], tm[keep], med[keep], cnt[keep]


def tip_profile(robot: object) -> tuple[np.ndarray, np.ndarray] | None:
    """The described nose's half-width profile: (depth behind the nose, half-width), m.

    From the head link's outline (:func:`pipeline.robot.link_outlines`, the outline the
    whole-body fit uses); None for a body without a described outline (a generic body).
    """
    from pipeline.robot import RobotDescription, link_outlines

    if not isinstance(robot, RobotDescription):
        return None
    poly = link_outlines(robot)[0]
    up = poly[poly[:, 1] >= 0.0]
    d, idx = np.unique(up[:, 0], return_index=True)
    h = up[idx, 1]
    keep = d <= 0.5 * float(d.max())  # the nose half of the head link
    return np.ascontiguousarray(d[keep]), np.ascontiguousarray(h[keep])


def _half_power(d: np.ndarray, q: np.ndarray, profile: object) -> np.ndarray:
    """Free tip: ``c d^p`` with ``q`` = (log c, p)."""
    return math.exp(q[0]) * d ** q[1]


def _half_described(d: np.ndarray, q: np.ndarray, profile: tuple[np.ndarray, np.ndarray]
                    ) -> np.ndarray:  # fmt: skip
    """The described tip widened by ``exp(q[0])``."""
    return math.exp(q[0]) * np.interp(d, profile[0], profile[1])


def tip_model(p: np.ndarray, sb: np.ndarray, tb: np.ndarray, ds: float, depth: float,
              half=_half_power, profile: object = None) -> np.ndarray:  # fmt: skip
    """Blurred tip's alpha at the points (sb, tb).

    ``p`` = (s_tip, t0, sigma_s, sigma_t, amplitude, floor, *shape) with the shape's
    parameters for ``half(depth, shape, profile)``, the outline's half-width at a depth
    behind the tip.  The outline ``|t - t0| < half`` is integrated over s' on a grid of
    step ``ds`` reaching ``depth`` behind the tip (behind it the slice is taken as at
    ``depth``), with the lateral blur in closed form.
    """
    stip, t0, sig_s, sig_t, amp, floor = p[:6]
    n = max(int(math.ceil(depth / ds)), 2)
    d = (np.arange(n) + 0.5) * ds  # depth behind the tip of the grid's s'
    h = half(np.r_[d, depth], p[6:], profile)
    tt = (tb - t0)[:, None]
    lat = ndtr((h[None, :-1] - tt) / sig_t) - ndtr((-h[None, :-1] - tt) / sig_t)
    z = (sb[:, None] - (stip - d)[None, :]) / sig_s
    g = np.exp(-0.5 * z * z) * (ds / (math.sqrt(2.0 * math.pi) * sig_s))
    back = ndtr((stip - depth - sb) / sig_s) * (ndtr((h[-1] - tb + t0) / sig_t)
                                               - ndtr((-h[-1] - tb + t0) / sig_t))  # fmt: skip
    return floor + amp * ((lat * g).sum(axis=1) + back)


def _fit_one(sb, tb, ab, w, mpp, s05, half, profile, shape0, shape_lo, shape_hi, shape_scale):
    """Least-squares fit of one tip model; (result, bounds lo, hi)."""
    x0 = np.r_[s05 + 0.2 * mpp, 0.0, 0.8 * mpp, 0.8 * mpp, 1.0, 0.0, shape0]
    lo = np.r_[s05 - TIP_FIT_MAX_SHIFT_PX * mpp, -2.0 * mpp, 0.05 * mpp, 0.05 * mpp, 0.5, -0.3,
               shape_lo]  # fmt: skip
    hi = np.r_[s05 + TIP_FIT_MAX_SHIFT_PX * mpp, 2.0 * mpp, TIP_FIT_MAX_BLUR_PX * mpp,
               TIP_FIT_MAX_BLUR_PX * mpp, 1.5, 0.3, shape_hi]  # fmt: skip
    ds = mpp / 6.0
    depth = (TIP_FIT_BACK_PX + TIP_FIT_MAX_SHIFT_PX + 3.0 * TIP_FIT_MAX_BLUR_PX) * mpp
    r = least_squares(lambda p: w * (tip_model(p, sb, tb, ds, depth, half, profile) - ab),
                      x0, bounds=(lo, hi), max_nfev=100,
                      x_scale=np.r_[mpp, mpp, mpp, mpp, 0.1, 0.1, shape_scale])  # fmt: skip
    return r, lo, hi


def fit_tip(s: np.ndarray, t: np.ndarray, a: np.ndarray, mpp: float, s05: float,
            profile: tuple[np.ndarray, np.ndarray] | None = None
            ) -> tuple[float, dict[str, float | str]]:  # fmt: skip
    """The blurred tip (:func:`tip_model`) fitted to pooled nose samples.

    Parameters
    ----------
    s, t, a
        pooled soft-mask samples around the nose (head frame, m) and their alpha.
    mpp
        metres per pixel.
    s05
        the 0.5 crossing of the on-axis profile (start value; sets the fitted region,
        ``TIP_FIT_BACK_PX`` behind to ``TIP_FIT_FRONT_PX`` in front of it).
    profile
        the described nose (:func:`tip_profile`), or None.

    Returns
    -------
    s_tip, info
        the fitted tip's s (m) and the chosen fit's parameters (``info["shape"]`` is
        ``"described"`` or ``"power"``).  s_tip is NaN when the fit is refused: too few
        samples, no convergence, or the tip or a blur width at its bound.
    """
    sel = (s > s05 - TIP_FIT_BACK_PX * mpp) & (s < s05 + TIP_FIT_FRONT_PX * mpp)
    if np.count_nonzero(sel) < 200:
        return float("nan"), {}
    sb, tb, ab, cnt = _binned_2d(s[sel], t[sel], a[sel], 0.5 * mpp, 5)
    if sb.size < 40:
        return float("nan"), {}
    w = np.sqrt(cnt)
    half_span = max(float(np.max(np.abs(tb))), mpp)
    fits = []
    try:
        lc0 = math.log(half_span / math.sqrt(3.0 * mpp))
        fits.append(("power", *_fit_one(sb, tb, ab, w, mpp, s05, _half_power, None,
                                        [lc0, 0.5], [lc0 - 6.0, 0.2], [lc0 + 6.0, 2.0],
                                        [0.3, 0.1])))  # fmt: skip
        if profile is not None:
            fits.append(("described", *_fit_one(sb, tb, ab, w, mpp, s05, _half_described,
                                                profile, [0.0], [-1.0], [1.0], [0.1])))
    except (ValueError, FloatingPointError):
        return float("nan"), {}
    # the described tip unless the samples contradict it: the free tip's misfit is a
    # fraction of the described one's
    ssr = {f[0]: float(np.sum(f[1].fun ** 2)) for f in fits}
    use = "described" if "described" in ssr and (
        ssr["power"] > ssr["described"] / DESCRIBED_MISFIT_RATIO**2) else "power"  # fmt: skip
    name, r, lo, hi = next(f for f in fits if f[0] == use)
    keys = ("s_tip", "t0", "sigma_s", "sigma_t", "amplitude", "floor")
    keys += ("log_c", "power") if name == "power" else ("log_width_factor",)
    info: dict[str, float | str] = dict(zip(keys, map(float, r.x), strict=True))
    info["shape"] = name
    info["rms"] = float(np.sqrt(np.sum(r.fun**2) / np.sum(cnt)))
    for other, ro, _, _ in fits:
        info[f"rms_{other}"] = float(np.sqrt(np.sum(ro.fun**2) / np.sum(cnt)))
    k = [0, 2, 3]
    tol = 1e-3 * (hi[k] - lo[k])
    if not r.success or np.any(r.x[k] - lo[k] < tol) or np.any(hi[k] - r.x[k] < tol):
        return float("nan"), info
    return float(r.x[0]), info


def nose_offset(s: np.ndarray, t: np.ndarray, a: np.ndarray, mpp: float) -> float:
    """Distance from the head-window centroid to the nose, from pooled samples: the 0.5
    crossing of the pooled on-axis profile (cheap; a little inside the tip).

    Parameters
    ----------
    s, t, a
        soft-mask samples around the nose pooled over many frames, in each frame's head
        frame (origin at the window centroid, s forward along the axis, t across), and
        their alpha.
    mpp
        metres per pixel.

    Returns
    -------
    float
        the 0.5 crossing (m) of the pooled alpha profile on the axis (``|t| < 0.5 px``),
        binned at 1/4 px; NaN with too few samples.
    """
    s = np.asarray(s, float)
    t = np.asarray(t, float)
    a = np.asarray(a, float)
    on_axis = np.abs(t) < 0.5 * mpp
    if np.count_nonzero(on_axis) < 20:
        return float("nan")
    return _edge_crossing(s[on_axis], a[on_axis], mpp / 4.0)


def nose_tip(s: np.ndarray, t: np.ndarray, a: np.ndarray, mpp: float,
             profile: tuple[np.ndarray, np.ndarray] | None = None) -> float:  # fmt: skip
    """Distance from the head-window centroid to the nose's tip, from pooled samples.

    Parameters
    ----------
    s, t, a, mpp
        as for :func:`nose_offset`.
    profile
        the described nose (:func:`tip_profile`), or None (a free tip only).

    Returns
    -------
    float
        the tip (m) of the blurred outline fitted to the samples (:func:`fit_tip`): where
        the outline's half-width goes to zero; the 0.5 crossing (:func:`nose_offset`)
        when that fit is refused; NaN with too few samples.
    """
    s = np.asarray(s, float)
    t = np.asarray(t, float)
    a = np.asarray(a, float)
    s05 = nose_offset(s, t, a, mpp)
    if not math.isfinite(s05):
        return s05
    s_tip, _ = fit_tip(s, t, a, mpp, s05, profile)
    return s_tip if math.isfinite(s_tip) else s05
