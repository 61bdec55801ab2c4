"""Render-only outline variants: the same robot drawn with another outline.

A real robot never looks exactly like the description the tracker is given: its shell
is wider or narrower here and there, its nose and fin are shaped otherwise, its colours
differ.  A variant changes only what the virtual tank DRAWS: the kinematics, the links'
CM positions, the simulated truth and the sidecars stay those of the nominal robot, so
a folder rendered with a variant and tracked with the nominal description measures how
much the tracker relies on the outline (``RenderSettings.outline``,
``python -m pipeline.synth --outline perturbed``; docs/decisions/vision-outline-mismatch.md).

Variants (:data:`OUTLINE_VARIANTS`):

* ``"nominal"`` -- the description's outline (the default; the frames are the same bytes
  as without the option);
* ``"perturbed"`` -- :data:`PERTURBED`: the head link L0 15 % wider and the mid links
  L1, L2 (and the peduncle) 15 % narrower, the width scale blended over +-20 mm around
  J1; a pointier nose (the head's ellipse raised to the power 0.8 instead of 0.5); a
  shorter, narrower, shallow-forked caudal fin; other body and fin colours (green, white
  or magenta on the blue floor, dark blue-brown on the light floor);
* ``"perturbed-shape"`` and ``"perturbed-colours"`` -- its outline alone (nominal
  colours) and its colours alone (nominal outline): which of the two a tracker's error
  on ``"perturbed"`` comes from.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from pipeline.model.params import BodyParams
from pipeline.synth.fish_shape import FishShape

#: the names a folder's render settings may give (``RenderSettings.outline``)
OUTLINE_NAMES = ("nominal", "perturbed", "perturbed-shape", "perturbed-colours")

#: fish colours (BGR) of the perturbed outline on the blue floor (the nominal robot is
#: red, orange or yellow there)
_COLOURS_BLUE_VARIANT = {
    "green": (60, 150, 40),
    "white": (205, 210, 215),
    "magenta": (140, 50, 185),
}


@dataclass(frozen=True)
class VariantShape(FishShape):
    """A :class:`FishShape` with a width scale per link and another nose.

    ``width`` is the nominal profile with the head's ellipse raised to ``nose_power``
    (0.5: the nominal ellipse; larger: pointier), times ``head_width_scale`` on L0 and
    ``mid_width_scale`` behind J1 (L1, L2), blended by a smoothstep over
    +-``scale_blend`` around J1 (``s_j1`` behind the nose).  The fin's stalk starts at
    the scaled peduncle width, so body and fin meet.
    """

    head_width_scale: float = 1.0
    mid_width_scale: float = 1.0
    s_j1: float = 0.35
    scale_blend: float = 0.02
    nose_power: float = 0.5

    def width_scale(self, s: np.ndarray) -> np.ndarray:
        """The factor on the nominal width at arclengths ``s`` from the nose."""
        s = np.asarray(s, float)
        b = max(self.scale_blend, 1e-9)
        x = np.clip((s - (self.s_j1 - b)) / (2 * b), 0.0, 1.0)
        w = x * x * (3 - 2 * x)
        return self.head_width_scale + w * (self.mid_width_scale - self.head_width_scale)

    def width(self, s: np.ndarray, s_end: float) -> np.ndarray:
        """Full body width at arclength ``s`` from the nose (``s_end`` = nose to J3)."""
        s = np.asarray(s, float)
        sm = self.s_max_width
        u = np.clip(1.0 - ((sm - s) / sm) ** 2, 0.0, 1.0)
        nominal = super().width(s, s_end)
        w = np.where(s < sm, self.max_width * u**self.nose_power, nominal)
        return w * self.width_scale(s)

    def fin_local(self) -> np.ndarray:
        """The fin outline of the nominal drawing rule with the scaled peduncle."""
        base = {f.name: getattr(self, f.name) for f in fields(FishShape)}
        base["peduncle_width"] = self.peduncle_width * self.mid_width_scale
        return FishShape(**base).fin_local()


@dataclass(frozen=True)
class OutlineVariant:
    """How a variant changes the drawing of a robot (see the module docstring).

    ``shape_overrides`` replace fields of the nominal :class:`FishShape` (lengths in
    metres, not scaled with the robot: the variant is for the paper robot's size).
    ``draw_shape`` / ``draw_colours`` False keep the nominal outline / colours.
    """

    name: str
    draw_shape: bool = True
    draw_colours: bool = True
    head_width_scale: float = 1.15
    mid_width_scale: float = 0.85
    scale_blend: float = 0.02
    nose_power: float = 0.8
    shape_overrides: tuple[tuple[str, float], ...] = (
        ("fin_stalk", 0.03),
        ("fin_stalk_width", 0.014),
        ("fin_lobe_s", 0.10),
        ("fin_half_span", 0.058),
        ("fin_notch_s", 0.085),
        ("n_fin_edge", 10),
        ("n_side", 48),  # the J1 blend of the width scale needs the vertices
    )

    def shape(self, nominal: FishShape, body: BodyParams) -> FishShape:
        """The drawing form of the variant of ``nominal`` on the links ``body``."""
        if not self.draw_shape:
            return nominal
        base = {f.name: getattr(nominal, f.name) for f in fields(FishShape)}
        base.update(dict(self.shape_overrides))
        s_j1 = float(body.arrays()["length"][0])
        return VariantShape(**base, head_width_scale=self.head_width_scale,
                            mid_width_scale=self.mid_width_scale, s_j1=s_j1,
                            scale_blend=self.scale_blend,
                            nose_power=self.nose_power)  # fmt: skip

    def colours(self, look: str, seed: int) -> tuple[np.ndarray, np.ndarray, str] | None:
        """Body colour, fin colour (BGR float) and a name, varied per seed (None: the
        nominal colours).

        Drawn from a stream of their own, so the renderer's other draws (fin opacity,
        shadow direction) stay those of the nominal drawing.
        """
        if not self.draw_colours:
            return None
        rng = np.random.default_rng([int(seed), 0x0C1])
        if look == "dark_on_light":
            body = np.array([70.0, 48.0, 30.0]) * rng.uniform(0.85, 1.1)
            return body, body * rng.uniform(0.5, 0.75), "dark blue-brown"
        name = str(rng.choice(list(_COLOURS_BLUE_VARIANT)))
        body = np.array(_COLOURS_BLUE_VARIANT[name], float) * rng.uniform(0.9, 1.05)
        return body, body * rng.uniform(0.5, 0.7), name


#: the perturbed outline of the outline-mismatch benchmark
PERTURBED = OutlineVariant(name="perturbed")

#: variants by name (None: the nominal drawing)
OUTLINE_VARIANTS: dict[str, OutlineVariant | None] = {
    "nominal": None,
    "perturbed": PERTURBED,
    "perturbed-shape": OutlineVariant(name="perturbed-shape", draw_colours=False),
    "perturbed-colours": OutlineVariant(name="perturbed-colours", draw_shape=False),
}


def outline_variant(name: str) -> OutlineVariant | None:
    """The variant called ``name`` (None for ``"nominal"``); ValueError naming the known."""
    if name not in OUTLINE_VARIANTS:
        raise ValueError(f"outline must be one of {OUTLINE_NAMES}, got {name!r}")
    return OUTLINE_VARIANTS[name]


def variant_shape(name: str, nominal: FishShape, body: BodyParams) -> FishShape:
    """The shape to draw for the variant ``name`` (``nominal`` itself for "nominal")."""
    v = outline_variant(name)
    return nominal if v is None else v.shape(nominal, body)
