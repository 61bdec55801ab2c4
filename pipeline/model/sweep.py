"""Model-side sweep over tail-beat frequency x Ks x xi: the data of figs 7, 9 and 10.

``python -m pipeline.model.sweep --out results/model/sweep.csv`` simulates every
combination from rest and records the steady speed (mean over the last whole
cycles), the mean absolute servo power W_T and the efficiency eta = V/W_T of eq. (19).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline.io import atomic_write_csv, provenance
from pipeline.model.params import FishParams
from pipeline.model.simulate import TrialSetting, simulate


def steady_metrics(
    params: FishParams,
    *,
    tail_beat_frequency: float,
    ks_gmm_per_deg: float | None,
    xi_deg: float,
    duration: float = 20.0,
    n_cycles: int = 10,
    coefficients: dict[str, float] | None = None,
) -> dict[str, float]:
    """Steady speed (m/s), W_T (W) and efficiency (m/J) of one setting."""
    setting = TrialSetting(
        joint=None,
        ks_gmm_per_deg=ks_gmm_per_deg,
        tail_beat_frequency=tail_beat_frequency,
        xi_deg=xi_deg,
        duration=duration,
        dt=1.0 / 120.0,  # power is a 2f signal: sample it finely for the cycle mean
    )
    res = simulate(setting, params, coefficients=coefficients)
    if res.diverged:
        return {"steady_speed": np.nan, "mean_abs_power": np.nan, "efficiency": np.nan}
    v = res.steady_speed(n_cycles)
    w = res.mean_abs_power(n_cycles)
    return {"steady_speed": v, "mean_abs_power": w, "efficiency": v / w}


def sweep(
    params: FishParams | None = None,
    *,
    frequencies: Sequence[float],
    ks_values: Sequence[float | None],
    xi_values: Sequence[float],
    duration: float = 20.0,
    coefficients: dict[str, float] | None = None,
    progress: bool | None = None,
) -> pd.DataFrame:
    """Steady speed and efficiency on the grid ``frequencies x ks_values x xi_values``.

    ``None`` in ``ks_values`` is the rigid build (JN4).  Returns one row per setting
    with columns f_tail, ks_gmm_per_deg, rigid, xi_deg, steady_speed, mean_abs_power,
    efficiency, speed_bl_per_s.
    """
    params = params or FishParams()
    grid = [(f, k, x) for x in xi_values for k in ks_values for f in frequencies]
    rows = []
    disable = (not sys.stderr.isatty()) if progress is None else (not progress)
    for f, k, x in tqdm(grid, desc="sweep", disable=disable):
        m = steady_metrics(params, tail_beat_frequency=f, ks_gmm_per_deg=k, xi_deg=x,
                           duration=duration, coefficients=coefficients)
        rows.append({"f_tail": f, "ks_gmm_per_deg": np.nan if k is None else k,
                     "rigid": k is None, "xi_deg": x, **m})
    df = pd.DataFrame(rows)
    df["speed_bl_per_s"] = df["steady_speed"] / params.body.body_length
    return df


def _parse_ks(text: str) -> list[float | None]:
    out: list[float | None] = []
    for tok in text.split(","):
        tok = tok.strip().lower()
        out.append(None if tok in ("rigid", "inf", "none", "jn4") else float(tok))
    return out


def _parse_range(text: str) -> list[float]:
    if ":" in text:
        a, b, s = (float(v) for v in text.split(":"))
        return list(np.round(np.arange(a, b + s / 2, s), 6))
    return [float(v) for v in text.split(",")]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.model.sweep",
        description="Model sweep over tail-beat frequency x Ks x xi (figs 7, 9, 10 model side).",
    )
    ap.add_argument("--frequencies", default="1.2:3.2:0.1",
                    help="Hz: 'start:stop:step' or a comma list (default 1.2:3.2:0.1)")
    ap.add_argument("--ks", default="100,200,300,rigid",
                    help="one spring's Ks in g*mm/deg, comma list; 'rigid' = JN4")
    ap.add_argument("--xi", default="10,40,70", help="phase lags in degrees, comma list")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    ap.add_argument("--params", help="parameter file (JSON/YAML); default tables 1-4")
    ap.add_argument("--out", default="results/model/sweep.csv", help="output CSV")
    args = ap.parse_args(argv)
    try:
        params = FishParams.load(args.params) if args.params else FishParams()
        df = sweep(params, frequencies=_parse_range(args.frequencies), ks_values=_parse_ks(args.ks),
                   xi_values=_parse_range(args.xi), duration=args.duration)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    atomic_write_csv(args.out, df, provenance(
        [args.params] if args.params else [], frequencies=args.frequencies, ks=args.ks,
        xi=args.xi, duration=args.duration))
    print(f"wrote {args.out} ({len(df)} settings)")
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
