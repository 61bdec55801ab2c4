"""Result object, efficiency and the sweep tool."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from pipeline.model.simulate import TrialSetting, simulate  # noqa: E402
from pipeline.model.sweep import main as sweep_main  # noqa: E402


def test_result_to_pandas_and_plot(tmp_path):
    res = simulate(TrialSetting(joint="JN2", tail_beat_frequency=2.0, xi_deg=40, duration=6.0))
    df = res.to_pandas()
    for col in ("t", "x0", "y0", "theta0", "phi1", "phi2", "phi3", "vx", "vy", "f_tail",
                "tau1", "tau2"):
        assert col in df
    assert len(df) == 181
    fig = res.plot()
    fig.savefig(tmp_path / "sim.png")
    assert (tmp_path / "sim.png").stat().st_size > 10_000


def test_efficiency_definition():
    res = simulate(
        TrialSetting(joint="JN1", tail_beat_frequency=2.0, xi_deg=40, duration=10.0, dt=1 / 240)
    )
    m = res.whole_cycles(5)
    w = np.trapezoid(np.abs(res.torque[m] * res.phi_dot[m, :2]).sum(1), res.t[m]) / (
        res.t[m][-1] - res.t[m][0]
    )
    assert res.mean_abs_power(5) == pytest.approx(w)
    assert res.efficiency(5) == pytest.approx(res.steady_speed(5) / w)
    assert 0 < res.steady_speed(5) < 1.0


def test_sweep_cli(tmp_path):
    out = tmp_path / "s.csv"
    assert sweep_main(["--frequencies", "1.5,2.5", "--ks", "100,rigid", "--xi", "10",
                       "--duration", "8", "--out", str(out)]) == 0
    df = pd.read_csv(out, comment="#")
    assert len(df) == 4 and df.rigid.sum() == 2
    assert (df.efficiency > 0).all()
    assert sweep_main(["--ks", "-5", "--out", str(tmp_path / "bad.csv")]) == 2
    assert not (tmp_path / "bad.csv").exists()
