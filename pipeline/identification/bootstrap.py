"""Bootstrap intervals for a grey-box fit: what the coefficients would be on other data.

The Jacobian standard deviations of :mod:`pipeline.identification.identifiability` are
*local* (linearised at the solution) and assume the weighted residuals are white.  The
bootstrap makes neither assumption: it refits the coefficients on resampled data sets
and reads the spread of the refitted values.

Two resampling schemes
----------------------
``"trials"``
    (several experiments) draw K of the K trials with replacement and refit.  This is
    the honest scheme when trials differ in ways the model does not capture (regime
    dependence, trial-to-trial set-up): the interval then covers the coefficient's
    drift across trials, not just the measurement noise.
``"blocks"``
    (any number of trials, the only one possible for a single trial) a moving-block
    bootstrap of the residuals: y* = y_fit + r*, where r* is the fit's own residual cut
    into blocks of one tail-beat cycle (the residual's correlation time: it is dominated
    by the f and 2f harmonics) and reassembled in random order.  This keeps the
    residual's spectrum, which a white resampling of single samples would destroy.

Each replicate starts from the fitted solution (so it needs only a few iterations) and
is an independent task: the replicates run on :func:`pipeline.parallel.executor`
(local processes, or a Dask cluster for many replicates).

Coefficients the fit left at a bound are reported with the fraction of replicates that
stay at that bound; percentile intervals are given for every free coefficient.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from pipeline.identification.experiment import Experiment
from pipeline.identification.options import BootstrapOptions, ParallelOptions
from pipeline.parallel import executor

log = logging.getLogger(__name__)

@dataclasses.dataclass
class BootstrapResult:
    """Refitted coefficients of every replicate and their summary.

    Attributes
    ----------
    method : "trials" or "blocks"
    names : free coefficient names (the columns of ``samples``)
    samples : (B, p) refitted values; rows of failed replicates are NaN
    estimate : the original fit's values
    level : central interval probability (0.95 = 2.5 % .. 97.5 %)
    at_bound_fraction : per name, fraction of replicates ending on a bound
    """

    method: str
    names: list[str]
    samples: np.ndarray
    estimate: np.ndarray
    level: float
    at_bound_fraction: dict[str, float]
    n_failed: int

    @property
    def std(self) -> dict[str, float]:
        """Bootstrap standard deviation of each coefficient."""
        s = np.nanstd(self.samples, axis=0, ddof=1) if self.samples.shape[0] > 1 else \
            np.full(len(self.names), np.nan)
        return {n: float(v) for n, v in zip(self.names, s, strict=True)}

    @property
    def interval(self) -> dict[str, tuple[float, float]]:
        """Percentile interval at ``level`` of each coefficient."""
        a = 50.0 * (1.0 - self.level)
        lo = np.nanpercentile(self.samples, a, axis=0)
        hi = np.nanpercentile(self.samples, 100.0 - a, axis=0)
        return {n: (float(x), float(y)) for n, x, y in zip(self.names, lo, hi, strict=True)}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (what ``params.json`` records under ``bootstrap``)."""
        return {
            "method": self.method,
            "n_replicates": int(self.samples.shape[0]),
            "n_failed": self.n_failed,
            "level": self.level,
            "std": self.std,
            "interval": {k: list(v) for k, v in self.interval.items()},
            "at_bound_fraction": self.at_bound_fraction,
            "label": ("bootstrap over trials (resampled with replacement)"
                      if self.method == "trials" else
                      "moving-block residual bootstrap (blocks of one tail-beat cycle)"),
        }

    def to_pandas(self) -> pd.DataFrame:
        """One row per replicate, one column per coefficient."""
        return pd.DataFrame(self.samples, columns=self.names)

    def plot(self, ax: Any = None) -> Any:
        """Replicates relative to the estimate, one box per coefficient."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(7, 3.5))
        rel = self.samples / np.where(self.estimate == 0, 1.0, self.estimate)
        ok = ~np.isnan(rel).any(axis=1)
        ax.boxplot(rel[ok], tick_labels=self.names)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylabel("refitted / fitted value")
        ax.set_title(f"bootstrap ({self.method}, {int(ok.sum())} replicates)")
        return ax


def _replicate_blocks(
    experiments: Sequence[Experiment],
    fitted: Sequence[pd.DataFrame],
    outputs: Sequence[str],
    rng: np.random.Generator,
) -> list[Experiment]:
    out = []
    for exp, pred in zip(experiments, fitted, strict=True):
        block = max(2, int(round(1.0 / (exp.tail_beat_frequency * exp.dt))))
        new = dict(exp.outputs)
        # the same block positions for every output keep their cross-correlation
        n = exp.t.size
        b = int(min(block, n))
        starts = rng.integers(0, n - b + 1, size=int(np.ceil(n / b)))
        for name in outputs:
            sim = pred[name].to_numpy(float)
            res = exp.outputs[name] - sim
            res = np.where(np.isfinite(res), res, 0.0)
            resampled = np.concatenate([res[s:s + b] for s in starts])[:n]
            new[name] = sim + resampled
        out.append(dataclasses.replace(exp, outputs=new))
    return out


def _refit_task(args: tuple) -> tuple[np.ndarray, bool]:
    """One replicate: refit from the solution, serially (a task of the executor)."""
    from pipeline.identification.greybox import GreyBoxIdentifier

    settings, x0, names, experiments = args
    est = GreyBoxIdentifier(**settings)
    try:
        values, ok = est.fit_values(experiments, x0)
    except Exception as exc:  # a failed replicate is counted, never fatal
        log.warning("bootstrap replicate failed: %s", exc)
        return np.full(len(names), np.nan), False
    return np.array([values[n] for n in names], float), ok


def bootstrap(
    estimator: Any,
    experiments: Sequence[Experiment],
    options: BootstrapOptions,
    *,
    parallel: ParallelOptions | None = None,
) -> BootstrapResult:
    """Bootstrap the fitted :class:`GreyBoxIdentifier` ``estimator`` on ``experiments``.

    Parameters
    ----------
    estimator : a fitted GreyBoxIdentifier (it is not modified)
    experiments : the experiments it was fitted on
    options : replicates (>= 2), method ("trials": resample trials, "blocks":
        moving-block residual bootstrap, "auto": trials when there are at least 3, else
        blocks), interval level, each refit's iteration cap, resampling seed
    parallel : where the replicates run (see :mod:`pipeline.parallel`; default serial)
    """
    parallel = parallel or ParallelOptions()
    n_replicates, method, level = options.replicates, options.method, options.level
    if not hasattr(estimator, "x_"):
        raise ValueError("bootstrap needs a fitted estimator (call fit first)")
    experiments = list(experiments)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if n_replicates < 2:
        raise ValueError(f"n_replicates must be >= 2, got {n_replicates}")
    if method == "auto":
        method = "trials" if len(experiments) >= 3 else "blocks"
    if method == "trials" and len(experiments) < 2:
        raise ValueError("bootstrap over trials needs >= 2 experiments; use method='blocks'")
    if method not in ("trials", "blocks"):
        raise ValueError(f"unknown bootstrap method {method!r}")
    rng = np.random.default_rng(options.random_state)
    settings = estimator.get_params()
    settings.update(
        options=settings["options"].model_copy(
            update={"multi_start": 0, "max_nfev": options.max_nfev}),
        parallel=ParallelOptions(workers=1, scheduler="serial"),
    )
    # the per-trial heading nuisances are refitted in each replicate but not reported:
    # under trial resampling they are not the same parameters from one replicate to another
    names = [n for n in estimator.names_ if not n.startswith("heading_offset[")]
    x0 = dict(estimator.coef_)
    cols = [estimator.names_.index(n) for n in names]
    fitted = [estimator.predict(e) for e in experiments] if method == "blocks" else None
    tasks = []
    for _ in range(n_replicates):
        if method == "trials":
            idx = rng.integers(0, len(experiments), size=len(experiments))
            data = [experiments[i] for i in idx]
        else:
            data = _replicate_blocks(experiments, fitted, estimator.outputs, rng)
        tasks.append((settings, x0, names, data))
    from tqdm.auto import tqdm

    n_jobs, scheduler = parallel.workers, parallel.scheduler
    with executor(scheduler, workers=n_jobs) as pool:
        if n_jobs == 1 and scheduler in (None, "serial"):
            results = [_refit_task(t) for t in tqdm(tasks, desc="bootstrap", leave=False,
                                                    disable=None)]
        else:
            results = pool.map(_refit_task, tasks)
    samples = np.array([r[0] for r in results], float)
    n_failed = int(sum(not r[1] for r in results))
    lo, hi = estimator._lo[cols], estimator._hi[cols]
    span = hi - lo
    at_bound = {}
    for j, name in enumerate(names):
        col = samples[:, j]
        good = np.isfinite(col)
        near = (col[good] - lo[j] <= 1e-4 * span[j]) | (hi[j] - col[good] <= 1e-4 * span[j])
        at_bound[name] = float(near.mean()) if good.any() else float("nan")
    return BootstrapResult(method=method, names=names, samples=samples,
                           estimate=np.array([x0[n] for n in names], float), level=level,
                           at_bound_fraction=at_bound, n_failed=n_failed)
