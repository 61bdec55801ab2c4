"""Tracking stage: markerless pose of the robot fish in every video of a folder.

``python -m pipeline.vision --videos DIR --out results/tracks`` writes, per trial,
``<out>/<trial_id>.csv`` (contract columns ``t, x0, y0, theta0, xt, yt, quality`` plus
extras) and ``<out>/<trial_id>.json`` (summary).  The pure core is :func:`track_video`,
its options :class:`VisionOptions`; the steps are listed in :mod:`.tracker`.
"""

from pipeline.vision.options import VisionOptions
from pipeline.vision.result import EXTRA_COLUMNS, TrackResult
from pipeline.vision.tracker import track_video

__all__ = ["EXTRA_COLUMNS", "TrackResult", "VisionOptions", "track_video"]
