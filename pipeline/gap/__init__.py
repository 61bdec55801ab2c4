"""Sim-to-real gap diagnosis: where the model fails, which unmodelled effect, how far it closes.

Pure core: :func:`pipeline.gap.diagnose.diagnose` with :class:`pipeline.gap.options.GapOptions`;
the candidate library (protocol and registry) in :mod:`pipeline.gap.library`, its members
in :mod:`pipeline.gap.candidates` (effects), :mod:`pipeline.gap.camera`,
:mod:`pipeline.gap.wave` and :mod:`pipeline.gap.catchall`; residual decomposition in
:mod:`pipeline.gap.where`; CLI ``python -m pipeline.gap``; blind benchmark
``python -m pipeline.gap.bench``.
"""

from pipeline.gap.candidates import PhysicsCandidate
from pipeline.gap.catchall import CatchAllCandidate
from pipeline.gap.diagnose import CONTRACT_EFFECTS, diagnose, verdict_rule
from pipeline.gap.library import Candidate, candidate_classes, register_candidate
from pipeline.gap.options import GapOptions
from pipeline.gap.wave import WaveCandidate

__all__ = ["CONTRACT_EFFECTS", "Candidate", "CatchAllCandidate", "GapOptions",
           "PhysicsCandidate", "WaveCandidate", "candidate_classes", "diagnose",
           "register_candidate", "verdict_rule"]
