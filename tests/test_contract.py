"""Sidecar schema: round trip, every error path names the file and the key, folder listing."""

import copy
import json

import pytest

from pipeline.camera import PinholeCamera
from pipeline.contract import (
    QUALITY_FLAGS,
    STATE_COLUMNS,
    TRACK_COLUMNS,
    TRUTH_COLUMNS,
    Sidecar,
    check_frame_size,
    default_role,
    list_trials,
    load_sidecar,
    save_sidecar,
)
from pipeline.io import PipelineError


@pytest.fixture(scope="module")
def calibration():
    return PinholeCamera.default(640, 512).to_sidecar_calibration(swim_depth_m=0.02)


@pytest.fixture()
def good(calibration):
    return {
        "trial_id": "JN2_w24_xi40",
        "joint": "JN2",
        "ks_gmm_per_deg": 200.0,
        "omega": 24,
        "xi_deg": 40,
        "fps": 30.0,
        "calibration": copy.deepcopy(calibration),
        "tank_size_m": [5.0, 4.0],
    }


def _write(tmp_path, data, name="JN2_w24_xi40.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def test_round_trip(tmp_path, good):
    side = load_sidecar(_write(tmp_path, good))
    assert side.omega == 24.0 and side.joint == "JN2" and side.role is None
    out = save_sidecar(side, tmp_path / "copy" / "JN2_w24_xi40.json")
    again = load_sidecar(out)
    assert again == side
    text = json.loads(out.read_text())
    assert "role" not in text and text["ks_gmm_per_deg"] == 200.0
    assert not list((tmp_path / "copy").glob(".*tmp"))  # atomic: no temporary left


def test_rigid_joint_null_spring(tmp_path, good):
    good.update(joint="JN4", ks_gmm_per_deg=None)
    assert load_sidecar(_write(tmp_path, good)).ks_gmm_per_deg is None


@pytest.mark.parametrize(
    ("edit", "key", "words"),
    [
        (lambda d: d.pop("omega"), "omega", "missing"),
        (lambda d: d.pop("ks_gmm_per_deg"), "ks_gmm_per_deg", "missing"),
        (lambda d: d.update(colour="red"), "colour", "unknown key"),
        (lambda d: d["calibration"].update(focal=1000), "calibration.focal", "unknown key"),
        (lambda d: d.update(omega="28"), "omega", "valid number"),
        (lambda d: d.update(omega=True), "omega", "valid number"),
        (lambda d: d.update(joint="JN5"), "joint", "JN1"),
        (lambda d: d.update(role="train"), "role", "identification"),
        (lambda d: d.update(role=None), "role", "null"),
        (lambda d: d.update(fps=-5), "fps", "greater than 0"),
        (lambda d: d.update(tank_size_m=[5.0]), "tank_size_m", "length, width"),
        (
            lambda d: d["calibration"].update(dist_coeffs=[0.1, 0.2, 0.3]),
            "calibration.dist_coeffs",
            "4, 5",
        ),
        (
            lambda d: d["calibration"].__setitem__(
                "tank_corners_px", [[0, 0], [1, "x"], [5, 5], [0, 5]]
            ),
            "calibration.tank_corners_px[1][1]",
            "valid number",
        ),  # fmt: skip
        (lambda d: d.update(calibration={"swim_depth_m": 0.0}), "calibration", "tank_corners_px"),
    ],
)
def test_error_names_file_and_key(tmp_path, good, edit, key, words):
    edit(good)
    path = _write(tmp_path, good)
    with pytest.raises(PipelineError) as exc:
        load_sidecar(path)
    msg = str(exc.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert f"'{key}'" in msg
    assert words in msg


def test_non_convex_corners(tmp_path, good):
    c = good["calibration"]["tank_corners_px"]
    c[1], c[2] = c[2], c[1]  # swapped corners: a bow tie
    path = _write(tmp_path, good)
    with pytest.raises(PipelineError, match=r"calibration\.tank_corners_px.*convex") as exc:
        load_sidecar(path)
    assert str(path) in str(exc.value)


def test_trial_id_must_be_stem(tmp_path, good):
    path = _write(tmp_path, good, name="other.json")
    with pytest.raises(PipelineError, match=r"other\.json: key 'trial_id'.*'other'"):
        load_sidecar(path)


def test_missing_file_and_bad_json(tmp_path):
    with pytest.raises(PipelineError, match=r"nothere\.json: sidecar missing"):
        load_sidecar(tmp_path / "nothere.json")
    path = _write(tmp_path, '{"trial_id": "x",', name="x.json")
    with pytest.raises(PipelineError, match=r"x\.json: invalid JSON at line 1"):
        load_sidecar(path)
    path = _write(tmp_path, "[1, 2]", name="y.json")
    with pytest.raises(PipelineError, match=r"y\.json: top level must be a JSON object"):
        load_sidecar(path)


def test_corners_outside_frame(tmp_path, good):
    side = load_sidecar(_write(tmp_path, good))
    check_frame_size(side, 640, 512)
    with pytest.raises(PipelineError, match=r"'calibration\.tank_corners_px'.*320x256"):
        check_frame_size(side, 320, 256, path="v/JN2_w24_xi40.json")


def test_default_role(good):
    ident = Sidecar.model_validate({**good, "joint": "JN1", "omega": 28, "xi_deg": 70})
    assert default_role(ident) == "identification"
    assert default_role(Sidecar.model_validate(good)) == "validation"
    forced = Sidecar.model_validate({**good, "role": "identification"})
    assert default_role(forced) == "identification"


def test_list_trials_reports_orphans(tmp_path, good):
    (tmp_path / "JN2_w24_xi40.mp4").write_bytes(b"")
    _write(tmp_path, good)
    (tmp_path / "lonely.avi").write_bytes(b"")
    (tmp_path / "ghost.json").write_text("{}")
    entries = {e.trial_id: e for e in list_trials(tmp_path)}
    assert entries["JN2_w24_xi40"].ok
    assert entries["JN2_w24_xi40"].sidecar_path.name == "JN2_w24_xi40.json"
    assert not entries["lonely"].ok and "no sidecar" in entries["lonely"].error
    assert not entries["ghost"].ok and "without video" in entries["ghost"].error
    with pytest.raises(PipelineError, match="video folder not found"):
        list_trials(tmp_path / "nope")


def test_columns():
    assert TRACK_COLUMNS == ["t", "x0", "y0", "theta0", "xt", "yt", "quality"]
    assert {"vx_std", "f_tail_std", "x0_std"} <= set(STATE_COLUMNS)
    assert TRUTH_COLUMNS[:7] == ["t", "x0", "y0", "theta0", "phi1", "phi2", "phi3"]
    assert set(QUALITY_FLAGS) == {"ok", "lost", "wall", "reflection"}


# ---------------------------------------------------------------- ranges and cross-key checks
@pytest.mark.parametrize(
    ("edit", "key", "range_text"),
    [
        (lambda d: d.update(xi_deg=7000), "xi_deg", "-180...180"),
        (lambda d: d.update(xi_deg=-181), "xi_deg", "-180...180"),
        (lambda d: d.update(omega=280), "omega", "(0, 100]"),
        (lambda d: d.update(fps=30000), "fps", "(0, 1000]"),
        (lambda d: d.update(ks_gmm_per_deg=1e6), "ks_gmm_per_deg", "0...10000"),
        (lambda d: d.update(ks_gmm_per_deg=-1), "ks_gmm_per_deg", "0...10000"),
        (lambda d: d.update(tank_size_m=[500.0, 4.0]), "tank_size_m", "(0, 100]"),
        (lambda d: d["calibration"].update(swim_depth_m=20.0), "calibration.swim_depth_m",
         "0...2"),
        (lambda d: d["calibration"].update(dist_coeffs=[1e5, 0, 0, 0, 0]),
         "calibration.dist_coeffs", "1000"),
    ],
)
def test_number_out_of_range_names_the_range(tmp_path, good, edit, key, range_text):
    edit(good)
    path = _write(tmp_path, good)
    with pytest.raises(PipelineError) as exc:
        load_sidecar(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and f"'{key}'" in msg
    assert range_text in msg, msg


@pytest.mark.parametrize(("joint", "ks", "words"), [
    ("JN1", None, "has a torsion spring"),
    ("JN3", None, "has a torsion spring"),
    ("JN4", 100.0, "rigid build"),
    ("JN4", 0.0, "rigid build"),
])
def test_joint_and_spring_must_agree(tmp_path, good, joint, ks, words):
    good.update(joint=joint, ks_gmm_per_deg=ks)
    path = _write(tmp_path, good)
    with pytest.raises(PipelineError, match=words) as exc:
        load_sidecar(path)
    assert str(path) in str(exc.value) and "'ks_gmm_per_deg'" in str(exc.value)


def _ordered(good, order, *, camera_model=True):
    cal = good["calibration"]
    c = [cal["tank_corners_px"][i] for i in order]
    good["calibration"] = ({**cal, "tank_corners_px": c} if camera_model
                           else {"tank_corners_px": c})
    return c


@pytest.mark.parametrize("camera_model", [True, False])
@pytest.mark.parametrize("order", [[3, 2, 1, 0], [0, 3, 2, 1], [1, 0, 3, 2]])
def test_mirrored_corner_order_refused_with_a_fix(tmp_path, good, order, camera_model):
    """Corners clockwise on the screen are a mirrored world: refused; the fix loads."""
    _ordered(good, order, camera_model=camera_model)
    path = _write(tmp_path, good)
    with pytest.raises(PipelineError, match="mirrored world") as exc:
        load_sidecar(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and "'calibration.tank_corners_px'" in msg
    fixed = json.loads(msg.split("e.g. ", 1)[1].split(" (world", 1)[0])
    good["calibration"]["tank_corners_px"] = fixed
    load_sidecar(_write(tmp_path, good))  # the suggested order passes every check


@pytest.mark.parametrize("camera_model", [True, False])
@pytest.mark.parametrize("order", [[1, 2, 3, 0], [3, 0, 1, 2]])
def test_corners_rotated_by_one_refused(tmp_path, good, order, camera_model):
    """L and W swapped (corners rotated by one) contradict tank_size_m: refused."""
    _ordered(good, order, camera_model=camera_model)
    path = _write(tmp_path, good)
    with pytest.raises(PipelineError, match="rotated by one") as exc:
        load_sidecar(path)
    assert "tank_size_m [5.0, 4.0]" in str(exc.value) and "\n" not in str(exc.value)
    # the same corners with the tank size swapped describe a consistent 4 x 5 tank
    good["tank_size_m"] = [4.0, 5.0]
    load_sidecar(_write(tmp_path, good))


def test_mirrored_homography_refused(tmp_path, good):
    side = Sidecar.model_validate(good)
    from pipeline.camera import CameraModel

    h = CameraModel.from_sidecar(side).H
    good["calibration"] = {"homography": h.tolist(), "camera_matrix":
                           good["calibration"]["camera_matrix"]}
    load_sidecar(_write(tmp_path, good))
    mirrored = h.copy()
    mirrored[1] = -mirrored[1]
    good["calibration"]["homography"] = mirrored.tolist()
    with pytest.raises(PipelineError, match=r"'calibration\.homography' maps the image to a "
                                            r"mirrored world"):
        load_sidecar(_write(tmp_path, good))


@pytest.mark.parametrize("seed", range(0, 40, 3))
@pytest.mark.parametrize("size", [(1280, 1024), (640, 512), (320, 256)])
def test_every_lab_camera_of_the_virtual_tank_passes(tmp_path, good, seed, size):
    """The jittered cameras of the virtual tank (perspective, tilt, lens) all load."""
    good["calibration"] = PinholeCamera.default(*size, seed=seed).to_sidecar_calibration()
    load_sidecar(_write(tmp_path, good))
    good["calibration"] = {"tank_corners_px": good["calibration"]["tank_corners_px"]}
    load_sidecar(_write(tmp_path, good))


@pytest.mark.parametrize("tilt", [(25.0, 0.0), (0.0, 25.0)])
def test_tilted_view_without_camera_model_passes(tmp_path, good, tilt):
    """Perspective of a camera 25 deg off vertical does not pass for swapped sides."""
    cam = PinholeCamera.default(1280, 1024, tilt_deg=tilt, focal_px=600, camera_height_m=6)
    good["calibration"] = {"tank_corners_px": cam.tank_corners_px().tolist()}
    load_sidecar(_write(tmp_path, good))


def test_check_tracks_refuses_ok_rows_without_position(tmp_path):
    import numpy as np
    import pandas as pd

    from pipeline.contract import check_tracks

    df = pd.DataFrame({"t": np.arange(5) / 30, "x0": [1.0, np.nan, 1.2, 1.3, np.nan],
                       "y0": 2.0, "theta0": 0.0, "xt": np.nan, "yt": np.nan,
                       "quality": ["ok", "ok", "ok", "ok", "lost"]})
    with pytest.raises(PipelineError, match=r"tr\.csv: 1 row\(s\) flagged 'ok' without a "
                                            r"finite x0, y0 \(first: row 1"):
        check_tracks(df, tmp_path / "tr.csv")
    df.loc[1, "quality"] = "lost"
    check_tracks(df, tmp_path / "tr.csv")  # lost rows may lack a position; xt, yt may
    with pytest.raises(PipelineError, match="lack column"):
        check_tracks(df.drop(columns="quality"), tmp_path / "tr.csv")
