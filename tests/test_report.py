"""Validation (eq. 18, table 5 naming) and the report stage end to end."""

import json

import numpy as np
import pandas as pd
import pytest

from pipeline.identification.cli import main as ident_main
from pipeline.io import atomic_write_csv
from pipeline.report.cli import main as report_main
from pipeline.report.validation import eq18, paper_name, steady_speed
from pipeline.synth.generate import RenderSettings, make_folder
from pipeline.synth.measurement import states_from_truth
from pipeline.synth.trials import TrialSpec


def test_paper_names():
    assert paper_name("JN1", 18, 10) == "v1,1"
    assert paper_name("JN1", 28, 70) == "v2,6"
    assert paper_name("JN3", 22, 10) == "JN3 v1,3"
    assert paper_name("JN1", 24, 40) == "vxi40,4"


def test_eq18_rmse_and_normalisation():
    y = np.array([0.0, 1.0, 2.0, 3.0])
    s = y + np.array([0.1, -0.1, 0.1, -0.1])
    r, rn = eq18(y, s)
    assert r == pytest.approx(0.1)
    assert rn == pytest.approx(0.1 / 3.0)


def test_steady_speed_over_whole_cycles():
    t = np.arange(0, 10, 1 / 30)
    x = 0.3 * t + 0.01 * np.sin(2 * np.pi * 2 * t)
    assert steady_speed(t, x, np.zeros_like(t), 2.0, 5) == pytest.approx(0.3, rel=0.02)


@pytest.fixture(scope="module")
def pipeline_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    videos, states = root / "videos", root / "results" / "states"
    specs = [TrialSpec(trial_id=t, joint=j, omega=w, xi_deg=x, seed=k)
             for k, (t, j, w, x) in enumerate([("JN1_w28_xi70", "JN1", 28, 70.0),
                                               ("JN1_w22_xi10", "JN1", 22, 10.0),
                                               ("JN2_w20_xi70", "JN2", 20, 70.0)])]
    make_folder(specs, videos, settings=RenderSettings(width=320, height=256), workers=1,
                render=False, max_duration_s=8.0, progress=False)
    for p in sorted((videos / "truth").glob("JN*.csv")):
        atomic_write_csv(states / p.name, states_from_truth(pd.read_csv(p, comment="#"), seed=3))
    params = root / "results" / "identification" / "params.json"
    assert ident_main(["--states", str(states), "--videos", str(videos), "--out", str(params),
                       "--free", "cd3", "cma", "--start", "cIa=0.1", "cf0=0.01", "cf12=0.01",
                       "cf3=0.01", "cd0=5.69", "cd12=0.014"]) == 0
    return root, videos, states, params


def test_validate_and_report(pipeline_dirs):
    root, videos, states, params = pipeline_dirs
    vdir = root / "results" / "validation"
    assert report_main(["validate", "--states", str(states), "--videos", str(videos),
                        "--params", str(params), "--out", str(vdir),
                        "--curve-frequencies", "1.5,2.3"]) == 0
    table = pd.read_csv(vdir / "table5.csv", comment="#")
    assert set(table["mode"]) == {"v2,6", "v1,3", "JN2 v2,2"}
    for c in ("dVx", "dVy", "dV", "dVx_norm", "dVy_norm", "dV_norm"):
        assert table[c].notna().all()
    # the data were made by the model itself: RMSE near the injected noise (3 mm/s)
    assert table.dVx.max() < 0.015
    out = root / "results" / "report.md"
    assert report_main(["report", "--validation", str(vdir), "--params", str(params),
                        "--videos", str(videos), "--figures", str(root / "results" / "figures"),
                        "--out", str(out), "--gap-section", str(root / "none.md")]) == 0
    text = out.read_text()
    for needle in ("Table 5", "v2,6 (ident.)", "Headline numbers", "fig10.png", "cd3"):
        assert needle in text
    for fig in ("fig5", "fig6", "fig7", "fig8", "fig9", "fig10"):
        assert (root / "results" / "figures" / f"{fig}.png").stat().st_size > 20_000
    heads = json.loads((vdir / "headline.json").read_text())
    assert heads["measured_max_speed"]["m_per_s"] > 0.1


def test_report_without_inputs_fails_cleanly(tmp_path):
    out = tmp_path / "report.md"
    rc = report_main(["report", "--validation", str(tmp_path), "--params",
                      str(tmp_path / "params.json"), "--out", str(out)])
    assert rc == 2 and not out.exists()
    rc = report_main(["validate", "--states", str(tmp_path), "--videos", str(tmp_path),
                      "--params", str(tmp_path / "params.json"), "--out", str(tmp_path / "v")])
    assert rc == 2 and not (tmp_path / "v" / "table5.csv").exists()


def test_failed_rows_in_table5_and_the_status_section():
    from pipeline.report.cli import status_section
    from pipeline.report.validation import table5_markdown
    from pipeline.status import TrialFailure

    ok = {"trial_id": "JN1_w28_xi70", "mode": "v2,6", "role": "identification", "dVx": 0.02,
          "dVy": 0.01, "dV": 0.015, "dVx_norm": 0.1, "dVy_norm": 0.2, "dV_norm": 0.3,
          "status": "ok"}
    f = TrialFailure("JN4_w24_xi70", "tracking", "a.mp4: not a video; export it again",
                     role="validation", joint="JN4", omega=24.0, xi_deg=70.0)
    assert f.status == "failed: tracking: a.mp4: not a video; export it again"
    table = pd.DataFrame([ok, {"trial_id": f.trial_id, "mode": paper_name("JN4", 24, 70),
                               "role": f.role, "status": f.status}])
    md = table5_markdown(table)
    assert "| JN4 v2,4 | JN4_w24_xi70 | failed (tracking) | — |" in md
    assert "| v2,6 (ident.) | JN1_w28_xi70 | 0.020 | 0.010 | 0.015 |" in md
    lines = status_section(table)
    assert lines[0] == "## Trial status" and "**1 of 2 trials failed**" in lines[2]
    assert lines[4] == ("- `JN4_w24_xi70` (validation) failed at **tracking**: a.mp4: not a "
                        "video; export it again")
    assert "All 1 trials passed" in status_section(table.iloc[:1])[2]
