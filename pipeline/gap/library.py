"""The candidate library of the gap diagnosis: the :class:`Candidate` protocol and its registry.

A candidate explains the measured Vx, Vy of a set of trials.  After ``fit`` it holds, per
trial, its in-sample residual (for the BIC) and its held-out residual (for the ranking),
``trial id -> {signal: measured - model}``, and ``n_params_``.  Two stages:

* ``"effect"`` -- refitted from the model like the null: the base coefficients the
  diagnosis refits plus the effect's ``size``, with the per-trial nuisances
  (:class:`pipeline.gap.candidates.PhysicsCandidate`, built as ``cls(name, **fit_kw)``;
  the fits run in parallel).  Every effect of :data:`pipeline.model.effects.EFFECTS` is
  one, unless a registered class claims its name.
* ``"residual"`` -- built on the fitted null's residuals (``cls(null, options=...)``),
  e.g. the wave's turn model and the catch-all.

The diagnosis iterates :func:`candidate_classes`.  Adding a candidate is one class,
decorated with :func:`register_candidate`, in any module imported before the diagnosis
runs (the built-in ones are in :data:`BUILTIN_MODULES`).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from pipeline.gap.core import SIGNALS
from pipeline.identification.experiment import Experiment

#: modules holding the built-in candidates (imported by :func:`candidate_classes`)
BUILTIN_MODULES = ("pipeline.gap.candidates", "pipeline.gap.camera", "pipeline.gap.wave",
                   "pipeline.gap.catchall")


class Candidate:
    """Base class of the gap candidates (the plugin protocol).

    Class attributes
    ----------------
    name : the candidate's name (a contract effect's, or its own); the verdict's label
    stage : ``"effect"`` or ``"residual"`` (see the module docstring)
    named : the verdict may name it; False for a flexible model whose win is "unknown"
    deterministic : a deterministic refit; it passes the verdict only with ΔBIC < 0
    description : one line: what the candidate stands for
    """

    name: str = "candidate"
    stage: ClassVar[str] = "residual"
    named: ClassVar[bool] = True
    deterministic: ClassVar[bool] = False
    description: ClassVar[str] = ""

    @classmethod
    def applicable(cls, name: str, experiments: Sequence[Experiment]) -> str | None:
        """Why the candidate cannot be tested on ``experiments`` (None: it can)."""
        return None

    def fit(self, experiments: Sequence[Experiment]) -> Candidate:
        raise NotImplementedError

    def predict(self, experiment: Experiment) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def score(self, experiments: Sequence[Experiment]) -> float:
        """Negative RMSE (m/s) of Vx, Vy on ``experiments`` (greater is better)."""
        sq, n = 0.0, 0
        for e in experiments:
            pred = self.predict(e)
            for s in SIGNALS:
                r = e.outputs[s] - pred[s]
                r = r[np.isfinite(r)]
                sq += float(r @ r)
                n += r.size
        return -math.sqrt(sq / max(n, 1))

    def extra_params(self, null: Candidate) -> int:
        """Parameters over the null's, for the ΔBIC."""
        return int(self.n_params_ - null.n_params_)

    def describe(self) -> dict[str, Any]:
        """JSON-able parameters of the fitted candidate (``diagnosis.json``)."""
        return {"n_params": self.n_params_}


_REGISTERED: dict[str, type[Candidate]] = {}


def register_candidate(cls: type[Candidate]) -> type[Candidate]:
    """Class decorator: add a candidate to the library under ``cls.name``.

    A name already registered is replaced (a plugin may override a built-in).
    """
    if not isinstance(cls.name, str) or cls.name in ("null", "candidate"):
        raise ValueError(f"{cls.__name__}: a registered candidate needs its own name")
    _REGISTERED[cls.name] = cls
    return cls


def unregister_candidate(name: str) -> None:
    """Remove a registered candidate (the built-in effects come back as plain effects)."""
    _REGISTERED.pop(name, None)


def candidate_classes() -> dict[str, type[Candidate]]:
    """Name -> class of every candidate but the null, in library order.

    The model's effects first (:data:`pipeline.model.effects.EFFECTS` order), each the
    class registered under its name or else the generic effect candidate; then the other
    registered candidates in registration order.
    """
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)
    from pipeline.gap.candidates import PhysicsCandidate
    from pipeline.model.effects import EFFECTS

    out: dict[str, type[Candidate]] = {n: _REGISTERED.get(n, PhysicsCandidate) for n in EFFECTS}
    out.update({n: c for n, c in _REGISTERED.items() if n not in out})
    return out


def library(exclude: Sequence[str] = ()) -> dict[str, list[tuple[str, type[Candidate]]]]:
    """The candidates to fit, by stage (``"effect"``, ``"residual"``), ``exclude`` left out."""
    out: dict[str, list[tuple[str, type[Candidate]]]] = {"effect": [], "residual": []}
    for name, cls in candidate_classes().items():
        if name not in exclude:
            out[cls.stage].append((name, cls))
    return out


def candidate_names(*, named: bool | None = None, deterministic: bool | None = None
                    ) -> tuple[str, ...]:
    """Names of the library's candidates, optionally only the (non-)named/deterministic."""
    return tuple(n for n, c in candidate_classes().items()
                 if (named is None or c.named == named)
                 and (deterministic is None or c.deterministic == deterministic))
