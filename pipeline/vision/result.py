"""The tracking stage's result: :class:`TrackResult` (tracks table, summary, overlays)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from pipeline.contract import (
    DEFAULT_TANK_SIZE_M,
    QUALITY_LOST,
    QUALITY_OK,
    QUALITY_REFLECTION,
    QUALITY_WALL,
    TRACK_COLUMNS,
)

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

#: extra columns of the tracks table (after the contract's TRACK_COLUMNS).
EXTRA_COLUMNS: list[str] = [
    "frame", "u0", "v0", "ut", "vt", "area_px", "n_blobs", "contrast", "score", "glare_frac",
    "front_m", "win_width_m", "win_area_m2", "washed_frac", "pose_fit", "fit_x0", "fit_y0",
    "fit_resid", "fit_std_m", "fit_cover", "phi1", "phi2", "phi3", "phi1_std", "phi2_std",
    "phi3_std", "chain_x0", "chain_y0", "chain_theta0", "chain_resid",
]  # fmt: skip


@dataclass
class TrackResult:
    """Tracks of one video and what happened while making them.

    Attributes
    ----------
    tracks : DataFrame
        one row per frame: the contract's ``t, x0, y0, theta0, xt, yt, quality`` and
        :data:`EXTRA_COLUMNS` (frame index, pixel positions, blob area, blob count,
        contrast in floor sigmas, head-tail shape score, glare fraction).
    summary : dict
        JSON-ready: frames, lost count, fps used, warnings, learned appearance, timing.
    overlays : dict
        frame index -> outline / CM / fin tip / head axis in frame pixels.
    """

    tracks: pd.DataFrame
    summary: dict[str, Any]
    overlays: dict[int, dict[str, Any]] = field(default_factory=dict)

    def to_pandas(self) -> pd.DataFrame:
        """The tracks table (a copy)."""
        return self.tracks.copy()

    def plot(self) -> Figure:
        """Figure: trajectory in the tank coloured by quality flag, and heading vs time."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        df = self.tracks
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 8), height_ratios=[3, 2])
        colours = {QUALITY_OK: "tab:blue", QUALITY_WALL: "tab:orange",
                   QUALITY_REFLECTION: "tab:red"}  # fmt: skip
        ax1.plot(df.xt, df.yt, color="0.7", lw=0.8, label="fin tip")
        for q, c in colours.items():
            m = df.quality == q
            if m.any():
                ax1.scatter(df.x0[m], df.y0[m], s=4, color=c, label=f"CM ({q})")
        L, W = self.summary.get("tank_size_m", list(DEFAULT_TANK_SIZE_M))
        ax1.add_patch(plt.Rectangle((0, 0), L, W, fill=False, color="k", lw=1))
        ax1.set_aspect("equal")
        ax1.set_xlabel("x (m)")
        ax1.set_ylabel("y (m)")
        ax1.set_title(f"{self.summary.get('trial_id', '')}: head-link CM and fin tip")
        ax1.legend(loc="upper right", fontsize=8)
        ax2.plot(df.t, np.degrees(df.theta0), color="tab:blue", lw=1)
        lost = (df.quality == QUALITY_LOST).to_numpy()
        if lost.any():
            ymin, ymax = ax2.get_ylim()
            ax2.fill_between(df.t, ymin, ymax, where=lost, color="0.6", alpha=0.4, step="mid",
                             label="lost")  # fmt: skip
            ax2.set_ylim(ymin, ymax)
        for q in (QUALITY_WALL, QUALITY_REFLECTION):
            m = df.quality == q
            if m.any():
                ax2.scatter(df.t[m], np.degrees(df.theta0[m]), s=8, color=colours[q], label=q)
        ax2.set_xlabel("t (s)")
        ax2.set_ylabel("theta0 (deg)")
        if ax2.get_legend_handles_labels()[0]:
            ax2.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        return fig

    def overlay(self, frame: np.ndarray, index: int) -> np.ndarray:
        """Draw frame ``index``'s outline, head axis, CM and fin tip on a copy of ``frame``."""
        from pipeline.vision.overlay import draw_overlay

        return draw_overlay(frame, self.overlays.get(index))


def summary_line(summary: dict[str, Any]) -> str:
    """One human line: frames, lost, flags."""
    q = summary["quality_counts"]
    return (
        f"{summary['trial_id']}: {summary['frames_decoded']} frames decoded, "
        f"{q['ok']} ok, {q['lost']} lost, {q['wall']} wall, {q['reflection']} reflection "
        f"at {summary['fps_used']:g} fps"
    )


def tracked_columns() -> Sequence[str]:
    """All columns of the tracks table, contract ones first."""
    return TRACK_COLUMNS + EXTRA_COLUMNS
