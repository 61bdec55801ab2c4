"""Background model of a trial: per-pixel temporal median and MAD over sample frames.

Why a median over frames spread in time: the robot is the only object that moves
through the tank, so at a floor pixel it is present in a minority of the samples and
the median is the floor.  Caustics, glare shimmer and sensor noise make the floor itself
vary; the per-pixel MAD (median absolute deviation) of the samples measures that
variability, and the foreground test divides by it -- a shimmering glare patch needs a
much larger change to count as foreground than a quiet tile.  The MAD is robust to
*sparse* events (glitter fragments, a caustic line passing once) which a standard
deviation would not be.

Refinements that keep the median safe when the fish rests (a trial starts from rest):

* fish exclusion: where the fish was found in a sample, its region is masked out of
  that sample (level 0), with a shadow zone around it (level 1, used only when too few
  free samples remain); pixels where the fish was in every sample take the least
  fish-like sample along the contrast direction and are counted in
  :attr:`BackgroundModel.uncertain_px`;
* the statistics are computed lazily in tiles, only where the tracker looks (a band
  along the swim path), so the model costs a fraction of the decoding time;
* while tracking, a tracked frame (with the fish's box masked out) replaces the oldest
  sample now and then (:meth:`BackgroundModel.replace_sample`), so tiles computed later
  in the trial see a current floor (slow light drift, slow caustics).

A linked low-resolution model (every ``step``-th pixel of the learning samples) covers
the whole frame for the global search when the fish is lost.
"""

from __future__ import annotations

import numpy as np

from pipeline.vision._kernels import stack_stats


class BackgroundModel:
    """Median / MAD background from sample frames, computed lazily in tiles.

    Parameters
    ----------
    samples
        sample frames (H, W, 3) uint8, spread over the video.
    tile : keyword-only
        tile size in px of the lazily computed statistics.
    min_valid : keyword-only
        fewest free samples before samples near the fish are used too.

    Notes
    -----
    Exclusions are kept as small per-sample masks (not full-frame arrays) and applied
    when a tile is computed; changing them marks only the tiles they touch for
    recomputation, so the rounds of fish exclusion in the learning phase cost little.
    A low-resolution model made by :meth:`lowres` follows this model's exclusions.
    """

    def __init__(self, samples: list[np.ndarray], *, tile: int = 32, min_valid: int = 5) -> None:
        if not samples:
            raise ValueError("no sample frames")
        self.samples = samples
        self.H, self.W = samples[0].shape[:2]
        self.tile = int(tile)
        self.min_valid = int(min_valid)
        self.d = np.zeros(3)
        # per sample: (x0, y0, x1, y1, levels or None, level) with levels 2 = background,
        # 1 = near the fish (shadow zone), 0 = the fish
        self._excl: list[list[tuple[int, int, int, int, np.ndarray | None, int]]] = [
            [] for _ in samples
        ]
        self._children: list[tuple[BackgroundModel, int]] = []
        self._lo_of: list[np.ndarray | None] = [None] * len(samples)  # low-res twin
        self.med = np.zeros((self.H, self.W, 3), np.float32)
        self.madc = np.zeros((self.H, self.W, 3), np.float32)
        self.madd = np.zeros((self.H, self.W), np.float32)
        self.nvalid = np.zeros((self.H, self.W), np.int16)
        self._done = np.zeros((-(-self.H // self.tile), -(-self.W // self.tile)), bool)

    # ---- configuration ------------------------------------------------------------
    def _dirty(self, x0: int, y0: int, x1: int, y1: int) -> None:
        t = self.tile
        ty0, ty1 = max(0, y0 // t), max(0, -(-y1 // t))
        tx0, tx1 = max(0, x0 // t), max(0, -(-x1 // t))
        self._done[ty0:ty1, tx0:tx1] = False

    def set_direction(self, d: np.ndarray) -> None:
        """Contrast direction for :attr:`madd`; invalidates every tile."""
        self.d = np.asarray(d, float).copy()
        self._done[:] = False

    def reset_exclusions(self) -> None:
        """Use every sample everywhere again (here and in the linked low-res models)."""
        for entries in self._excl:
            for x0, y0, x1, y1, _, _ in entries:
                self._dirty(x0, y0, x1, y1)
            entries.clear()
        for child, _ in self._children:
            child.reset_exclusions()

    def exclude(self, k: int, x0: float, y0: float, x1: float, y1: float, level: int = 0) -> None:
        """Lower sample ``k``'s validity in the box [x0, x1) x [y0, y1) to ``level``."""
        bx0, by0 = max(0, int(x0)), max(0, int(y0))
        bx1, by1 = min(self.W, int(x1)), min(self.H, int(y1))
        if bx1 > bx0 and by1 > by0:
            self._excl[k].append((bx0, by0, bx1, by1, None, int(level)))
            self._dirty(bx0, by0, bx1, by1)
        for child, step in self._children:
            if k >= len(child.samples) or child.samples[k] is not self._lo_of[k]:
                continue  # a replaced sample: the low-res model keeps its own
            o = step // 2
            child.exclude(k, -(-(x0 - o) // step), -(-(y0 - o) // step),
                          -(-(x1 - o) // step), -(-(y1 - o) // step), level)  # fmt: skip

    def exclude_levels(self, k: int, levels: np.ndarray, origin: tuple[int, int]) -> None:
        """Lower sample ``k``'s validity to ``levels`` (uint8, 0/1/2) placed at ``origin``."""
        x0, y0 = int(origin[0]), int(origin[1])
        h, w = levels.shape
        cx0, cy0 = max(0, x0), max(0, y0)
        cx1, cy1 = min(self.W, x0 + w), min(self.H, y0 + h)
        if cx1 > cx0 and cy1 > cy0:
            sub = np.ascontiguousarray(levels[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0])
            self._excl[k].append((cx0, cy0, cx1, cy1, sub, 0))
            self._dirty(cx0, cy0, cx1, cy1)
        for child, step in self._children:
            if k >= len(child.samples) or child.samples[k] is not self._lo_of[k]:
                continue
            o = step // 2
            jx0, jy0 = -(-(x0 - o) // step), -(-(y0 - o) // step)
            ox, oy = jx0 * step + o - x0, jy0 * step + o - y0
            child.exclude_levels(k, levels[oy::step, ox::step], (jx0, jy0))

    def replace_sample(self, k: int, frame: np.ndarray,
                       boxes: list[tuple[int, int, int, int, int]]) -> None:  # fmt: skip
        """Put ``frame`` in place of sample ``k``, with exclusion boxes (x0, y0, x1, y1, level).

        Used while tracking: a bank of recent frames, each with the fish's own box masked
        out, keeps the median current (lighting drift, slow caustics) for the tiles the
        fish reaches later.  Tiles already computed are kept; linked low-res models keep
        their own (learning) samples.
        """
        self.samples[k] = frame
        self._excl[k] = []
        self._lo_of[k] = None
        for x0, y0, x1, y1, level in boxes:
            bx0, by0 = max(0, int(x0)), max(0, int(y0))
            bx1, by1 = min(self.W, int(x1)), min(self.H, int(y1))
            if bx1 > bx0 and by1 > by0:
                self._excl[k].append((bx0, by0, bx1, by1, None, int(level)))

    # ---- statistics -----------------------------------------------------------------
    def _valid_stack(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        valid = np.full((len(self.samples), y1 - y0, x1 - x0), 2, np.uint8)
        for k, entries in enumerate(self._excl):
            for ex0, ey0, ex1, ey1, lev, level in entries:
                ix0, iy0 = max(x0, ex0), max(y0, ey0)
                ix1, iy1 = min(x1, ex1), min(y1, ey1)
                if ix1 <= ix0 or iy1 <= iy0:
                    continue
                sub = valid[k, iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
                if lev is None:
                    np.minimum(sub, level, out=sub)
                else:
                    np.minimum(sub, lev[iy0 - ey0 : iy1 - ey0, ix0 - ex0 : ix1 - ex0], out=sub)
        return valid

    def _compute_tiles(self, ty0: int, ty1: int, tx0: int, tx1: int) -> None:
        """Statistics of the block of tiles [ty0, ty1) x [tx0, tx1) in one kernel call.

        Every pixel's statistics depend on its own samples only, so a block gives the
        same values as its tiles one by one; one call per block saves the per-call
        stacking, validity masks and dispatch (~80 us per 16x16 tile, a third of its
        cost when the tracker asked for tiles one at a time).
        """
        t = self.tile
        y0, x0 = ty0 * t, tx0 * t
        y1, x1 = min(self.H, ty1 * t), min(self.W, tx1 * t)
        stack = np.stack([s[y0:y1, x0:x1] for s in self.samples])
        stack_stats(
            stack, self._valid_stack(x0, y0, x1, y1), self.d, self.min_valid,
            self.med[y0:y1, x0:x1], self.madc[y0:y1, x0:x1],
            self.madd[y0:y1, x0:x1], self.nvalid[y0:y1, x0:x1],
        )  # fmt: skip
        self._done[ty0:ty1, tx0:tx1] = True

    def valid_mask(self, k: int) -> np.ndarray:
        """Full validity map (H, W) of sample ``k`` (2 free, 1 near the fish, 0 fish)."""
        out = np.full((self.H, self.W), 2, np.uint8)
        for ex0, ey0, ex1, ey1, lev, level in self._excl[k]:
            sub = out[ey0:ey1, ex0:ex1]
            np.minimum(sub, level if lev is None else lev, out=sub)
        return out

    def ensure(self, x0: int, y0: int, x1: int, y1: int) -> None:
        """Compute the statistics of every tile touching [x0, x1) x [y0, y1)."""
        t = self.tile
        ty0, ty1 = max(0, y0 // t), min(self._done.shape[0], -(-y1 // t))
        tx0, tx1 = max(0, x0 // t), min(self._done.shape[1], -(-x1 // t))
        block = self._done[ty0:ty1, tx0:tx1]
        if block.all():
            return
        # cover the missing tiles with few rectangles (greedy: from the first missing
        # tile in raster order, as wide as the run of missing tiles, then as tall as the
        # rows below are missing over that width); the fish entering new floor typically
        # asks for a row or a column of tiles at once
        todo = ~block
        for ty, tx in zip(*np.nonzero(todo), strict=True):
            if not todo[ty, tx]:
                continue
            tx_end = tx + 1
            while tx_end < todo.shape[1] and todo[ty, tx_end]:
                tx_end += 1
            ty_end = ty + 1
            while ty_end < todo.shape[0] and todo[ty_end, tx:tx_end].all():
                ty_end += 1
            todo[ty:ty_end, tx:tx_end] = False
            self._compute_tiles(ty0 + ty, ty0 + ty_end, tx0 + tx, tx0 + tx_end)

    def region(
        self, x0: int, y0: int, x1: int, y1: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Median (h, w, 3), per-channel MAD (h, w, 3) and MAD along d (h, w) of a box."""
        self.ensure(x0, y0, x1, y1)
        return self.med[y0:y1, x0:x1], self.madc[y0:y1, x0:x1], self.madd[y0:y1, x0:x1]

    def compute_all(self) -> None:
        """Compute every tile not yet computed."""
        self.ensure(0, 0, self.W, self.H)

    def lowres(self, step: int) -> BackgroundModel:
        """Linked model of every ``step``-th pixel of the same samples.

        Exclusions made here (after this call) are passed on to it, and mark its tiles
        for recomputation; call :meth:`compute_all` on it.
        """
        lo = BackgroundModel(
            [np.ascontiguousarray(lowres_view(s, step)) for s in self.samples],
            tile=32,
            min_valid=self.min_valid,
        )
        lo.d = self.d.copy()
        self._children.append((lo, step))
        self._lo_of = [lo.samples[k] for k in range(len(self.samples))]
        return lo

    @property
    def computed_tiles(self) -> np.ndarray:
        """Which tiles' statistics are computed, (tiles down, tiles across) bool (a view:
        read it, do not write it)."""
        return self._done

    @property
    def computed_fraction(self) -> float:
        """Fraction of the frame whose statistics were computed."""
        return float(self._done.mean())

    @property
    def uncertain_px(self) -> int:
        """Computed pixels where the fish was in every sample (plain median used)."""
        return int(np.count_nonzero(self.nvalid < 0))


def lowres_view(frame: np.ndarray, step: int) -> np.ndarray:
    """Every ``step``-th pixel, starting at the centre of the first ``step`` block (a view)."""
    o = step // 2
    return frame[o::step, o::step]


def lowres_to_full(u: float | np.ndarray, step: int) -> float | np.ndarray:
    """Low-resolution pixel coordinate -> full-resolution pixel coordinate."""
    return np.asarray(u) * step + step // 2
