"""Camera-to-table homography from ArUco markers on a synthetic, perspective top-down frame."""

import json

import cv2
import numpy as np
import pytest

from clon.robot.sim.scene import SIM_BASE, render_scene
from clon.robot.table_calibration import (
    DEFAULT_LAYOUT,
    BaseToTable,
    MarkerLayout,
    TableCalibration,
    TableCalibrationError,
    calibrate_table,
    check_image,
)


@pytest.fixture(scope="module")
def scene():
    return render_scene((0.22, 0.17))


def test_homography_maps_pixels_to_table_within_a_millimetre(scene):
    cal = calibrate_table(scene.image_bgr, DEFAULT_LAYOUT)
    assert cal.marker_ids == [0, 1, 2, 3]
    pts = np.array([[0.05, 0.05], [0.35, 0.25], [0.2, 0.15], [0.1, 0.28]])
    truth_px = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), scene.table_to_pixel).reshape(-1, 2)
    assert np.abs(cal.pixel_to_table(truth_px) - pts).max() < 1e-3
    assert np.abs(cal.table_to_pixel(pts) - truth_px).max() < 1.0


def test_too_few_markers_is_named(scene):
    img = scene.image_bgr.copy()
    u, v = calibrate_table(img, DEFAULT_LAYOUT).table_to_pixel([[0.4, 0.3]])[0]
    img[int(v) - 40 : int(v) + 40, int(u) - 40 : int(u) + 40] = 200  # hide marker 2
    with pytest.raises(TableCalibrationError, match="at least 4.*found \\[0, 1, 3\\]"):
        calibrate_table(img, DEFAULT_LAYOUT)


def test_files_round_trip_and_validate(tmp_path, scene):
    cal = calibrate_table(scene.image_bgr, DEFAULT_LAYOUT)
    back = TableCalibration.load(cal.save(tmp_path / "table.json"))
    assert np.allclose(back.homography, cal.homography) and back.image_size == (640, 480)
    with pytest.raises(TableCalibrationError, match="1280x720.*640x480"):
        back.check_image_size(1280, 720)
    base = BaseToTable.load(SIM_BASE.save(tmp_path / "base.json"))
    assert np.allclose(base.table_to_base((0.20, -0.05)), 0.0, atol=1e-12)  # the base origin
    assert np.allclose(base.table_to_base((0.20, 0.20), 0.01), [0.25, 0.0, 0.01])
    (tmp_path / "swap.json").write_text(json.dumps(base.to_json()))
    with pytest.raises(TableCalibrationError, match="clon.table_homography"):
        TableCalibration.load(tmp_path / "swap.json")  # a base file passed as the table file
    with pytest.raises(TableCalibrationError, match="at least 4 markers"):
        MarkerLayout.from_json({"markers": {"0": [0, 0]}})


def test_check_image_and_cli(tmp_path, scene, capsys):
    from clon.cli import main
    from clon.fileio import write_image_atomic

    img = check_image(scene.image_bgr, calibrate_table(scene.image_bgr, DEFAULT_LAYOUT), DEFAULT_LAYOUT)
    assert img.shape == scene.image_bgr.shape and (img != scene.image_bgr).any(axis=2).mean() > 0.01
    frame = write_image_atomic(tmp_path / "frame.png", scene.image_bgr)
    rc = main(["robot", "table-calibrate", "--image", str(frame), "--out", str(tmp_path / "t.json"),
               "--check", str(tmp_path / "check.png"), "--base-xyz", "0.05", "0.2", "0", "--base-yaw", "-90",
               "--base-out", str(tmp_path / "b.json")])
    assert rc == 0
    assert TableCalibration.load(tmp_path / "t.json").rms_error_m < 1e-4
    assert cv2.imread(str(tmp_path / "check.png")).shape == (480, 640, 3)
    assert BaseToTable.load(tmp_path / "b.json").yaw_deg == -90.0
    assert main(["robot", "table-calibrate", "--image", str(tmp_path / "none.png"), "--out", "x.json"]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.parametrize("kind,text,key", [
    ("table", '{"format": "clon.table_homography", "homography": [[1,0,0],[0,1,0],[0,0,1]], '
              '"homography": [[2,0,0],[0,2,0],[0,0,1]], "image_size": [640, 480]}', "homography"),
    ("base", '{"xyz_m": [0, 0, 0], "yaw_deg": 0, "yaw_deg": 90}', "yaw_deg"),
    ("layout", '{"dictionary": "DICT_4X4_50", "marker_size_m": 0.04, "markers": '
               '{"0": [0, 0], "1": [0.4, 0], "2": [0.4, 0.3], "3": [0, 0.3], "1": [0.1, 0.1]}}', "1"),
])
def test_duplicate_key_in_a_table_file_is_refused_naming_file_and_key(tmp_path, kind, text, key):
    path = tmp_path / f"{kind}.json"
    path.write_text(text)
    load = {"table": TableCalibration.load, "base": BaseToTable.load, "layout": MarkerLayout.load}[kind]
    with pytest.raises(TableCalibrationError, match=rf"^{path}: duplicate key '{key}' in one JSON object"):
        load(path)
