"""Importers of TRex / idtracker.ai / DeepLabCut tracks: files in the tools' own layouts,
built from a known trajectory projected with a distorted pinhole camera."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.camera import PinholeCamera
from pipeline.contract import TRACK_COLUMNS, Sidecar
from pipeline.io import PipelineError, read_csv
from pipeline.vision.importers import import_dlc, import_idtracker, import_trex, main

FPS = 30.0
N = 90
CM_PER_PX = 0.78
MISSING = [10, 11, 12, 40]  # frames without data in every source


@pytest.fixture(scope="module")
def cam():
    return PinholeCamera.default(640, 512)


@pytest.fixture(scope="module")
def truth():
    """Head-link CM on an arc across the tank, heading along the path plus a yaw wiggle."""
    t = np.arange(N) / FPS
    a = 0.25 * t  # rad along a circle of radius 1.2 m around (2.5, 2.0)
    x = 2.5 + 1.2 * np.cos(a - 1.8)
    y = 2.0 + 1.2 * np.sin(a - 1.8)
    theta = (a - 1.8) + np.pi / 2 + 0.15 * np.sin(2 * np.pi * 1.5 * t)
    u = np.c_[np.cos(theta), np.sin(theta)]
    n = np.c_[-np.sin(theta), np.cos(theta)]
    cm = np.c_[x, y]
    return {
        "t": t, "cm": cm, "theta": theta,
        "nose": cm + 0.19 * u,
        "head": cm + 0.05 * u,
        "tip": cm - 0.36 * u + 0.06 * np.sin(2 * np.pi * 1.5 * t)[:, None] * n,
    }  # fmt: skip


@pytest.fixture()
def sidecar_path(tmp_path, cam):
    return _write_sidecar(tmp_path, cam, fps=FPS)


def _write_sidecar(folder, cam, *, fps=None, trial_id="trialA"):
    d = {
        "trial_id": trial_id,
        "joint": "JN1",
        "ks_gmm_per_deg": 100,
        "omega": 28,
        "xi_deg": 70,
        "calibration": cam.to_sidecar_calibration(),
    }
    if fps is not None:
        d["fps"] = fps
    Sidecar.model_validate(d)  # the dict is a valid sidecar
    p = folder / f"{trial_id}.json"
    p.write_text(json.dumps(d))
    return p


def _check(df, truth, *, heading=True, tip=False, t_atol=1e-9):
    assert list(df.columns[: len(TRACK_COLUMNS)]) == TRACK_COLUMNS
    assert len(df) == N
    np.testing.assert_allclose(df["t"], truth["t"], rtol=0, atol=t_atol)
    lost = df["quality"] == "lost"
    assert sorted(np.flatnonzero(lost)) == MISSING
    assert df.loc[lost, ["x0", "y0", "theta0", "xt", "yt"]].isna().all().all()
    ok = ~lost
    assert (df.loc[ok, "quality"] == "ok").all()
    err_mm = 1e3 * np.hypot(*(df.loc[ok, ["x0", "y0"]].to_numpy() - truth["cm"][ok]).T)
    assert err_mm.max() < 1.0, err_mm.max()
    if heading:
        d = np.angle(np.exp(1j * (df.loc[ok, "theta0"].to_numpy() - truth["theta"][ok])))
        assert np.abs(d).max() < 2e-3
    else:
        assert df["theta0"].isna().all()
    if tip:
        e = 1e3 * np.hypot(*(df.loc[ok, ["xt", "yt"]].to_numpy() - truth["tip"][ok]).T)
        assert e.max() < 1.0
    else:
        assert df[["xt", "yt"]].isna().all().all()


# --------------------------------------------------------------------------------------
# TRex
# --------------------------------------------------------------------------------------


def _trex_arrays(cam, truth, *, store_cm_per_pixel=True):
    px = cam.project_xy(truth["cm"])
    ahead = cam.project_xy(
        truth["cm"] + 1e-3 * np.c_[np.cos(truth["theta"]), np.sin(truth["theta"])]
    )
    ang = np.arctan2(ahead[:, 1] - px[:, 1], ahead[:, 0] - px[:, 0])  # image angle, y down
    X, Y = px[:, 0] * CM_PER_PX, px[:, 1] * CM_PER_PX
    missing = np.zeros(N)
    missing[MISSING] = 1
    X[MISSING[:3]] = np.inf  # TRex writes inf for metrics it has no data for
    Y[MISSING[:2]] = np.inf
    Y[MISSING[2]] = np.nan
    ang[MISSING[:3]] = np.inf
    # frame 40: output_interpolate_positions gave finite X/Y, but missing = 1 there
    arrays = {
        "X#wcentroid": X, "Y#wcentroid": Y, "ANGLE": ang, "missing": missing,
        "frame": np.arange(N, dtype=float), "time": truth["t"].copy(),
        "SPEED#wcentroid": np.full(N, 1.0), "num_pixels": np.full(N, 400.0),
    }  # fmt: skip
    if store_cm_per_pixel:
        arrays["cm_per_pixel"] = np.array([CM_PER_PX])
        arrays["frame_rate"] = np.array([FPS])
    return arrays


def test_trex_npz_cm_with_missing_frames(tmp_path, cam, truth, sidecar_path):
    f = tmp_path / "video_fish0.npz"
    np.savez(f, **_trex_arrays(cam, truth))
    _check(import_trex(f, sidecar_path), truth)
    # the data folder + individual number finds the same file
    _check(import_trex(tmp_path, sidecar_path, individual=0), truth)


def test_trex_csv_needs_cm_per_pixel_and_uses_time_column(tmp_path, cam, truth):
    side = _write_sidecar(tmp_path, cam, fps=None)  # time from TRex's own 'time' column
    arrays = _trex_arrays(cam, truth, store_cm_per_pixel=False)
    f = tmp_path / "video_id0.csv"
    cols = ["frame"] + [k for k in arrays if k != "frame"]
    pd.DataFrame({k: arrays[k] for k in cols}).to_csv(f, index=False)  # writes inf / ""
    with pytest.raises(PipelineError, match="cm_per_pixel"):
        import_trex(f, side)
    _check(import_trex(f, side, cm_per_pixel=CM_PER_PX), truth)


def test_trex_px_units_and_frame_gaps(tmp_path, cam, truth, sidecar_path):
    arrays = _trex_arrays(cam, truth, store_cm_per_pixel=False)
    keep = np.setdiff1d(np.arange(N), MISSING[:3])  # TRex may skip frames altogether
    arrays = {k: (v[keep] if len(v) == N else v) for k, v in arrays.items()}
    arrays["X#wcentroid"] /= CM_PER_PX
    arrays["Y#wcentroid"] /= CM_PER_PX
    f = tmp_path / "clip_fish3.npz"
    np.savez(f, **arrays)
    df = import_trex(f, sidecar_path, units="px")
    _check(df, truth)
    assert df["frame"].tolist() == list(range(N))


def test_trex_head_position_is_shifted_to_head_cm(tmp_path, cam, truth, sidecar_path):
    arrays = _trex_arrays(cam, truth)
    nose_px = cam.project_xy(truth["nose"])
    arrays = {k: v for k, v in arrays.items() if "#" not in k}
    arrays["X"], arrays["Y"] = nose_px[:, 0] * CM_PER_PX, nose_px[:, 1] * CM_PER_PX
    arrays["X"][MISSING] = np.inf
    # the image angle at the nose (the axis is straight: same world heading)
    ahead = cam.project_xy(
        truth["nose"] + 1e-3 * np.c_[np.cos(truth["theta"]), np.sin(truth["theta"])]
    )
    arrays["ANGLE"] = np.arctan2(ahead[:, 1] - nose_px[:, 1], ahead[:, 0] - nose_px[:, 0])
    arrays["ANGLE"][MISSING] = np.inf
    f = tmp_path / "v_fish0.npz"
    np.savez(f, **arrays)
    _check(import_trex(f, sidecar_path, position="head"), truth)


def test_trex_nan_only_is_an_error(tmp_path, cam, truth, sidecar_path):
    arrays = _trex_arrays(cam, truth)
    arrays["X#wcentroid"][:] = np.inf
    f = tmp_path / "v_fish0.npz"
    np.savez(f, **arrays)
    with pytest.raises(PipelineError, match="no frame has a finite position"):
        import_trex(f, sidecar_path)


def test_trex_wrong_layout_is_an_error(tmp_path, sidecar_path):
    f = tmp_path / "v_fish0.npz"
    np.savez(f, foo=np.zeros(3))
    with pytest.raises(PipelineError, match="not a TRex export"):
        import_trex(f, sidecar_path)


# --------------------------------------------------------------------------------------
# idtracker.ai
# --------------------------------------------------------------------------------------


def _idtracker_dict(cam, truth):
    other = cam.project_xy(truth["cm"][::-1] + [0.3, -0.2])
    mine = cam.project_xy(truth["cm"])
    mine[MISSING] = np.nan
    traj = np.stack([other, mine], axis=1)  # (n_frames, n_animals, 2), our fish is #1
    return {
        "trajectories": traj, "version": "5.2.0", "video_paths": ["trialA.mp4"],
        "frames_per_second": FPS, "body_length": 60.0,
        "id_probabilities": np.ones((N, 2)),
        "areas": {"mean": [400, 410], "median": [400, 410], "std": [5, 5]},
    }  # fmt: skip


def test_idtracker_npy_dict(tmp_path, cam, truth):
    side = _write_sidecar(tmp_path, cam, fps=None)  # fps from 'frames_per_second'
    session = tmp_path / "session_trialA" / "trajectories"
    session.mkdir(parents=True)
    np.save(session / "with_gaps.npy", _idtracker_dict(cam, truth), allow_pickle=True)
    df = import_idtracker(session / "with_gaps.npy", side, individual=1)
    _check(df, truth, heading=False)
    _check(import_idtracker(session.parent, side, individual=1), truth, heading=False)
    with pytest.raises(PipelineError, match="not in the file"):
        import_idtracker(session / "with_gaps.npy", side, individual=2)


def test_idtracker_csv_both_layouts(tmp_path, cam, truth, sidecar_path):
    traj = _idtracker_dict(cam, truth)["trajectories"]
    flat = traj.reshape(N, -1)
    header = "x1,y1,x2,y2"
    old = tmp_path / "old" / "trajectories.csv"
    old.parent.mkdir()
    np.savetxt(old, flat, delimiter=",", header=header, fmt="%.6f", comments="")
    _check(import_idtracker(old, sidecar_path, individual=1), truth, heading=False)
    # newer export: leading 'seconds' column; no sidecar fps: the time column is used
    side = _write_sidecar(tmp_path / "old", cam, fps=None)
    new = tmp_path / "with_gaps_csv" / "trajectories.csv"
    new.parent.mkdir()
    np.savetxt(
        new,
        np.column_stack([truth["t"], flat]),
        delimiter=",",
        header="seconds," + header,
        fmt="%.6f",
        comments="",
    )
    _check(import_idtracker(new, side, individual=1), truth, heading=False, t_atol=1e-6)


def test_idtracker_nan_only_and_not_a_dict(tmp_path, cam, truth, sidecar_path):
    d = _idtracker_dict(cam, truth)
    d["trajectories"][:, 1] = np.nan
    f = tmp_path / "trajectories.npy"
    np.save(f, d, allow_pickle=True)
    with pytest.raises(PipelineError, match="no frame has a finite position"):
        import_idtracker(f, sidecar_path, individual=1)
    np.save(f, {"foo": 1}, allow_pickle=True)
    with pytest.raises(PipelineError, match="'trajectories'"):
        import_idtracker(f, sidecar_path)


# --------------------------------------------------------------------------------------
# DeepLabCut
# --------------------------------------------------------------------------------------


def _write_dlc(path, cam, truth, *, multi=False):
    scorer = "DLC_resnet50_robofishJan1shuffle1_100000"
    parts = {"snout": truth["nose"], "head": truth["head"], "tail_tip": truth["tip"]}
    rng = np.random.default_rng(0)
    cols, data = [], []
    for name, xy in parts.items():
        px = cam.project_xy(xy)
        lk = rng.uniform(0.7, 1.0, N) if name == "tail_tip" else rng.uniform(0.96, 1.0, N)
        if name in ("snout", "head"):
            lk[MISSING] = 0.1  # DLC always writes a guess; the likelihood flags it
        cols += [(scorer, "fish1", name, c) for c in ("x", "y", "likelihood")]
        data += [px[:, 0], px[:, 1], lk]
    frame = pd.DataFrame(np.column_stack(data), columns=pd.MultiIndex.from_tuples(cols))
    if not multi:
        frame.columns = frame.columns.droplevel(1)
        frame.columns.names = ["scorer", "bodyparts", "coords"]
    else:
        frame.columns.names = ["scorer", "individuals", "bodyparts", "coords"]
    frame.to_csv(path)  # DLC's own writer: DataFrame.to_csv of this MultiIndex table
    return path


def test_dlc_csv_three_header_rows(tmp_path, cam, truth, sidecar_path):
    f = _write_dlc(tmp_path / "trialADLC_resnet50.csv", cam, truth)
    first = f.read_text().splitlines()[:4]
    assert [r.split(",")[0] for r in first[:3]] == ["scorer", "bodyparts", "coords"]
    assert first[3].startswith("0,")
    _check(import_dlc(f, sidecar_path), truth, tip=True)


def test_dlc_multi_animal_and_tail_cutoff(tmp_path, cam, truth, sidecar_path):
    f = _write_dlc(tmp_path / "ma.csv", cam, truth, multi=True)
    df = import_dlc(
        f,
        sidecar_path,
        individual="fish1",
        nose="snout",
        head="head",
        tail="tail_tip",
        p_cutoff=0.9,
    )
    ok = df["quality"] == "ok"
    assert sorted(np.flatnonzero(~ok)) == MISSING
    assert df.loc[ok, "xt"].isna().any() and df.loc[ok, "xt"].notna().any()


def test_dlc_needs_fps_and_rejects_other_csv(tmp_path, cam, truth):
    side = _write_sidecar(tmp_path, cam, fps=None)
    f = _write_dlc(tmp_path / "x.csv", cam, truth)
    with pytest.raises(PipelineError, match="fps"):
        import_dlc(f, side)
    _check(import_dlc(f, side, fps=FPS), truth, tip=True)
    g = tmp_path / "plain.csv"
    g.write_text("a,b\n1,2\n")
    with pytest.raises(PipelineError, match="not a DeepLabCut CSV"):
        import_dlc(g, side, fps=FPS)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


def test_cli_writes_tracks_atomically(tmp_path, cam, truth, sidecar_path, capsys):
    f = _write_dlc(tmp_path / "in.csv", cam, truth)
    out = tmp_path / "results" / "tracks" / "trialA.csv"
    assert main(["dlc", str(f), "--sidecar", str(sidecar_path), "--out", str(out)]) == 0
    df = read_csv(out)
    _check(df, truth, tip=True, t_atol=1e-8)  # written with 9 significant digits
    assert out.read_text().startswith("# package:")
    assert "wrote" in capsys.readouterr().out


def test_cli_errors_write_nothing(tmp_path, cam, truth, sidecar_path, capsys):
    out = tmp_path / "tracks" / "trialA.csv"
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not a zip")
    cases = [
        ["trex", str(bad), "--sidecar", str(sidecar_path), "--out", str(out)],
        ["trex", str(tmp_path / "nope.npz"), "--sidecar", str(sidecar_path), "--out", str(out)],
        ["idtracker", str(bad), "--sidecar", str(tmp_path / "missing.json"), "--out", str(out)],
    ]
    arrays = _trex_arrays(cam, truth)
    arrays["X#wcentroid"][:] = np.nan
    nan_only = tmp_path / "nan_fish0.npz"
    np.savez(nan_only, **arrays)
    cases.append(["trex", str(nan_only), "--sidecar", str(sidecar_path), "--out", str(out)])
    side_bad = tmp_path / "trialA_bad" / "trialA.json"
    side_bad.parent.mkdir()
    side_bad.write_text(json.dumps({"trial_id": "trialA", "joint": "JN9"}))
    cases.append(["trex", str(nan_only), "--sidecar", str(side_bad), "--out", str(out)])
    for argv in cases:
        assert main(argv) != 0, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err, err
        assert not out.parent.exists() or not any(out.parent.iterdir())
    main(cases[0])  # the message names the file
    assert "broken.npz" in capsys.readouterr().err


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "trex" in capsys.readouterr().out


# --------------------------------------------------------------------------------------
# Real output files of the tools (tests/data/real, see its README)
# --------------------------------------------------------------------------------------

REAL = Path(__file__).parent / "data" / "real"
TREX_CSV = REAL / "trex" / "test_fish0.csv"
IDT_NPY = REAL / "idtracker" / "test_trajectories_idtrackerai.npy"
DLC_STEM = "golden_mouseDLC_dlcrnetms5_golden_mouseOct19shuffle1_2000"
DLC_H5 = REAL / "dlc" / f"{DLC_STEM}.h5"
DLC_CSV = REAL / "dlc" / f"{DLC_STEM}.csv"
MM_PER_PX = 1.0  # the real files' sidecar: 1 mm per pixel, image v down = world y down
TANK = (2.0, 1.5)


def _real_sidecar(folder, *, trial_id="real", tank=TANK, fps=None):
    """A sidecar mapping pixels to metres by a plain scale (x = u mm, y = W - v mm)."""
    s = MM_PER_PX * 1e-3
    d = {
        "trial_id": trial_id, "joint": "JN1", "ks_gmm_per_deg": 100, "omega": 28,
        "xi_deg": 70, "tank_size_m": list(tank),
        "calibration": {"homography": [[s, 0, 0], [0, -s, tank[1]], [0, 0, 1]]},
    }  # fmt: skip
    if fps is not None:
        d["fps"] = fps
    p = Path(folder) / f"{trial_id}.json"
    p.write_text(json.dumps(d))
    return p


def _px_to_world(u, v, tank=TANK):
    s = MM_PER_PX * 1e-3
    return np.asarray(u, float) * s, tank[1] - np.asarray(v, float) * s


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_real_trex_csv_units_in_headers(tmp_path, capsys):
    # TRex writes 'X#wcentroid (cm)', 'SPEED#wcentroid (cm/s)' and 'frame' twice
    header = TREX_CSV.read_text().splitlines()[0].split(",")
    assert "X#wcentroid (cm)" in header and header.count("frame") == 2
    side = _real_sidecar(tmp_path)
    with pytest.raises(PipelineError, match="cm-per-pixel"):
        import_trex(TREX_CSV, side)  # cm, and a CSV does not store cm_per_pixel
    cpp = 30.0 / 1024  # TRex's default meta_real_width (30 cm) over a 1024-px video
    df = import_trex(TREX_CSV, side, cm_per_pixel=cpp)
    raw = pd.read_csv(TREX_CSV)
    assert len(df) == len(raw) == 120 and (df["quality"] == "ok").all()
    # cm -> px -> m through the sidecar, to rounding
    x, y = _px_to_world(raw["X#wcentroid (cm)"] / cpp, raw["Y#wcentroid (cm)"] / cpp)
    np.testing.assert_allclose(df["x0"], x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(df["y0"], y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(df["t"], raw["time"], atol=1e-9)  # TRex's time, 25 fps
    # TRex's image angle (y down) becomes a world heading (y up): the sign flips
    d = np.angle(np.exp(1j * (df["theta0"].to_numpy() + raw["ANGLE"].to_numpy())))
    assert np.abs(d).max() < 1e-6
    # a header in px needs no cm_per_pixel; one contradicting --units is refused
    px = tmp_path / "px_fish0.csv"
    px.write_text(TREX_CSV.read_text().replace(" (cm)", " (px)"))
    got = import_trex(px, side)
    np.testing.assert_allclose(got["x0"], _px_to_world(raw["X#wcentroid (cm)"], 0)[0], atol=1e-9)
    with pytest.raises(PipelineError, match="contradicts the header"):
        import_trex(px, side, units="cm", cm_per_pixel=cpp)
    # mm in the header: converted to cm before cm_per_pixel
    mm = tmp_path / "mm_fish0.csv"
    mm.write_text(TREX_CSV.read_text().replace("X#wcentroid (cm)", "X#wcentroid (mm)")
                  .replace("Y#wcentroid (cm)", "Y#wcentroid (mm)"))  # fmt: skip
    got = import_trex(mm, side, cm_per_pixel=cpp)
    np.testing.assert_allclose(got["x0"], _px_to_world(raw["X#wcentroid (cm)"] / 10 / cpp, 0)[0],
                               atol=1e-9)  # fmt: skip
    # the CLI: exit 0, the file written
    out = tmp_path / "tracks" / "real.csv"
    rc, o, err = _run(["trex", TREX_CSV, "--sidecar", side, "--out", out,
                       "--cm-per-pixel", cpp], capsys)  # fmt: skip
    assert rc == 0 and err == "" and "120 ok" in o
    np.testing.assert_allclose(read_csv(out)["x0"], x, atol=1e-8)


def test_real_trex_csv_without_y_and_real_npz(tmp_path, capsys):
    side = _real_sidecar(tmp_path)
    out = tmp_path / "tracks" / "real.csv"
    rc, _, err = _run(["trex", REAL / "trex" / "test_fish0_x_only.csv", "--sidecar", side,
                       "--out", out, "--cm-per-pixel", 0.03], capsys)  # fmt: skip
    assert rc == 2 and err.count("\n") == 1
    assert "X#wcentroid but no Y#wcentroid" in err and "output_fields" in err
    assert not out.exists()
    # the npz: no cm_per_pixel stored, inf where TRex has no data, 'missing' flags
    npz = np.load(REAL / "trex" / "test_fish0.npz")
    df = import_trex(REAL / "trex" / "test_fish0.npz", side, cm_per_pixel=0.03)
    have = (npz["missing"] == 0) & np.isfinite(npz["X#wcentroid"])
    assert (df["quality"] == "ok").to_numpy().tolist() == have.tolist()
    x, _ = _px_to_world(npz["X#wcentroid"].astype(float) / 0.03, 0)
    np.testing.assert_allclose(df.loc[have, "x0"], x[have], atol=1e-9)


def _idtracker_csv(path, traj, *, version4, drop=()):
    """An idtracker.ai CSV export of ``traj`` written as its releases write it: <= 4
    ``numpy.savetxt`` with the default comment mark (header ``# x1,y1,...``), >= 5 with
    ``comments=""``; ``drop`` leaves out animals' column pairs (1-based)."""
    keep = [i for i in range(traj.shape[1]) if i + 1 not in drop]
    header = ",".join(f"{c}{i + 1}" for i in keep for c in ("x", "y"))
    flat = traj[:, keep].reshape(len(traj), -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    if version4:
        np.savetxt(path, flat, delimiter=",", header=header)
    else:
        np.savetxt(path, flat, delimiter=",", header=header, fmt="%.3f", comments="")
    return path


def test_real_idtracker_npy_and_csv_select_animal_by_name(tmp_path, capsys):
    real = np.load(IDT_NPY, allow_pickle=True).item()
    traj, fps = real["trajectories"], real["frames_per_second"]
    assert traj.shape == (508, 8, 2) and fps == 28
    side = _real_sidecar(tmp_path)  # no fps: idtracker.ai's frames_per_second is used
    df = import_idtracker(IDT_NPY, side, individual=3)
    x, y = _px_to_world(traj[:, 3, 0], traj[:, 3, 1])
    ok = np.isfinite(traj[:, 3, 0])
    np.testing.assert_allclose(df.loc[ok, "x0"], x[ok], atol=1e-9)
    np.testing.assert_allclose(df.loc[ok, "y0"], y[ok], atol=1e-9)
    assert (df.loc[~ok, "quality"] == "lost").all() and (~ok).sum() > 0
    np.testing.assert_allclose(df["t"], np.arange(508) / 28.0, atol=1e-12)
    # <= 4: header '# x1,y1,...', animal 2's pair missing: animal 4 is still animal 4
    old = _idtracker_csv(tmp_path / "v4" / "trajectories" / "with_gaps.trajectories.csv",
                         traj, version4=True, drop=(2,))  # fmt: skip
    assert old.read_text().startswith("# x1,y1,x3,y3,")
    (old.parent / "with_gaps.attributes.json").write_text(json.dumps({"frames_per_second": 28}))
    got = import_idtracker(old, side, individual=3)
    np.testing.assert_allclose(got["x0"], df["x0"], atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(got["t"], df["t"], atol=1e-12)  # fps from the attributes
    with pytest.raises(PipelineError, match=r"x2, y2\) not in the file.*1, 3-8"):
        import_idtracker(old, side, individual=1)
    # the session folder finds the <= 4 CSV beside where the .npy would be
    got = import_idtracker(tmp_path / "v4", side, individual=0)
    np.testing.assert_allclose(got["x0"].to_numpy()[ok], _px_to_world(traj[:, 0, 0], 0)[0][ok],
                               atol=1e-9)  # fmt: skip


def test_real_idtracker_5_layouts_and_truncated_npy(tmp_path, capsys):
    real = np.load(IDT_NPY, allow_pickle=True).item()
    traj = real["trajectories"]
    side = _real_sidecar(tmp_path)
    want = import_idtracker(IDT_NPY, side, individual=5)
    # 5.0 / 5.1: trajectories/<stem>/<stem>.trajectories.csv + <stem>.attributes.json
    sess = tmp_path / "session_x" / "trajectories"
    csv5 = _idtracker_csv(sess / "with_gaps" / "with_gaps.trajectories.csv", traj,
                          version4=False)  # fmt: skip
    (csv5.parent / "with_gaps.attributes.json").write_text(
        json.dumps({"frames_per_second": 28, "body_length": 58.0}))  # fmt: skip
    for src in (csv5, csv5.parent, sess.parent):
        got = import_idtracker(src, side, individual=5)
        np.testing.assert_allclose(got["x0"], want["x0"], atol=1.5e-6, equal_nan=True)  # %.3f
        np.testing.assert_allclose(got["t"], np.arange(508) / 28.0, atol=1e-12)
    # >= 5.2: <stem>_csv/trajectories.csv + attributes.json
    csv52 = _idtracker_csv(tmp_path / "s52" / "without_gaps_csv" / "trajectories.csv", traj,
                           version4=False)  # fmt: skip
    (csv52.parent / "attributes.json").write_text(json.dumps({"frames_per_second": 28}))
    got = import_idtracker(tmp_path / "s52", side, individual=5)
    np.testing.assert_allclose(got["t"], np.arange(508) / 28.0, atol=1e-12)
    # a truncated .npy (a copy cut short): one line, exit 2, nothing written
    cut = tmp_path / "with_gaps.npy"
    cut.write_bytes(IDT_NPY.read_bytes()[: IDT_NPY.stat().st_size // 2])
    out = tmp_path / "tracks" / "real.csv"
    rc, _, err = _run(["idtracker", cut, "--sidecar", side, "--out", out], capsys)
    assert rc == 2 and err.count("\n") == 1 and "with_gaps.npy" in err and "truncated" in err
    assert not out.exists()


def _dlc_world(raw, part, p_cutoff=0.6):
    """World points of one body part of the real DLC table, NaN below the cutoff."""
    sub = raw.xs(part, axis=1, level=1)
    sub.columns = sub.columns.droplevel(0)
    x, y = _px_to_world(sub["x"], sub["y"])
    bad = ~(sub["likelihood"].to_numpy() >= p_cutoff)
    x, y = np.where(bad, np.nan, x), np.where(bad, np.nan, y)
    return np.c_[x, y]


def test_real_dlc_h5_csv_and_chosen_parts(tmp_path, capsys):
    pytest.importorskip("tables")  # pandas reads HDF5 through PyTables (extra 'hdf5')
    side = _real_sidecar(tmp_path, fps=30)
    h5 = import_dlc(DLC_H5, side)
    csv = import_dlc(DLC_CSV, side)
    pd.testing.assert_frame_equal(h5, csv, rtol=0, atol=1e-9)
    # nose, neck (second head point) and tail_end chosen among the 27 parts by name
    raw = pd.read_hdf(DLC_H5)
    nose, neck = _dlc_world(raw, "nose"), _dlc_world(raw, "neck")
    u = nose - neck
    u /= np.hypot(u[:, 0], u[:, 1])[:, None]
    cm = nose - 0.19 * u
    ok = np.isfinite(cm).all(axis=1)
    assert 0 < ok.sum() < len(ok)
    assert (h5["quality"] == "ok").to_numpy().tolist() == ok.tolist()
    np.testing.assert_allclose(h5.loc[ok, ["x0", "y0"]].to_numpy(), cm[ok], atol=1e-9)
    tip = _dlc_world(raw, "tail_end")
    np.testing.assert_allclose(h5.loc[ok, ["xt", "yt"]].to_numpy(), tip[ok], atol=1e-9)
    out = tmp_path / "tracks" / "real.csv"
    rc, _, err = _run(["dlc", DLC_H5, "--sidecar", side, "--out", out], capsys)
    assert rc == 0 and err.count("\n") == 1
    assert err.startswith("note: ") and "--nose nose, --head neck, --tail tail_end" in err


def test_real_dlc_h5_without_pytables_is_one_line(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "tables", None)  # import tables -> ImportError
    side = _real_sidecar(tmp_path, fps=30)
    out = tmp_path / "tracks" / "real.csv"
    rc, _, err = _run(["dlc", DLC_H5, "--sidecar", side, "--out", out], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert "pip install tables" in err and "CSV" in err and not out.exists()


def test_real_dlc_csv_bom_cutoff_and_truncation(tmp_path, capsys):
    side = _real_sidecar(tmp_path, fps=30)
    want = import_dlc(DLC_CSV, side)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + DLC_CSV.read_bytes())  # Excel's 'CSV UTF-8'
    pd.testing.assert_frame_equal(import_dlc(bom, side), want)
    # no frame at likelihood 1: the message names --p-cutoff
    with pytest.raises(PipelineError, match="--p-cutoff"):
        import_dlc(DLC_CSV, side, p_cutoff=1.0)
    # cut in the middle of the last row's 10th number: that row dropped, a warning
    text = DLC_CSV.read_text()
    last = text.rstrip("\n").rsplit("\n", 1)[1]
    cut_at = len(text.rstrip("\n")) - len(last) + len(",".join(last.split(",")[:10])) - 3
    short = tmp_path / "short.csv"
    short.write_text(text[:cut_at])
    out = tmp_path / "tracks" / "real.csv"
    rc, _, err = _run(["dlc", short, "--sidecar", side, "--out", out], capsys)
    warn = [ln for ln in err.splitlines() if ln.startswith("warning: ")]
    assert rc == 0 and len(warn) == 1 and "cut short" in warn[0] and "10 of 82 fields" in warn[0]
    got = read_csv(out)
    assert len(got) == len(want) - 1
    np.testing.assert_allclose(got["x0"], want["x0"][:-1], atol=1e-8, equal_nan=True)


def test_real_dlc_positions_outside_the_tank_warn_with_counts(tmp_path, capsys):
    # a tank of 0.9 x 0.6 m at 1 mm/px: part of the mouse's path lies beyond it
    side = _real_sidecar(tmp_path, tank=(0.9, 0.6), fps=30)
    out = tmp_path / "tracks" / "real.csv"
    rc, _, err = _run(["dlc", DLC_CSV, "--sidecar", side, "--out", out], capsys)
    assert rc == 0
    got = read_csv(out)
    ok = got["quality"] == "ok"
    x, y = got.loc[ok, "x0"], got.loc[ok, "y0"]
    n_out = int(((x < 0) | (x > 0.9) | (y < 0) | (y > 0.6)).sum())
    assert 0 < n_out < ok.sum()
    warn = [ln for ln in err.splitlines() if ln.startswith("warning: ")]
    assert len(warn) == 1 and "--nose-offset" in warn[0]
    assert f"{n_out} of {int(ok.sum())} positions lie outside the tank" in warn[0]
    # the whole path inside a larger tank: no warning
    (tmp_path / "big").mkdir()
    big = _real_sidecar(tmp_path / "big", tank=(2.0, 1.5), fps=30)
    rc, _, err = _run(["dlc", DLC_CSV, "--sidecar", big, "--out", out], capsys)
    assert rc == 0 and "outside the tank" not in err
