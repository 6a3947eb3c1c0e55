"""BOP dataset reader (clon.artifacts.bop_dataset) and results I/O + RLE (clon.artifacts.bop_results)."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from clon.artifacts import bop_dataset, bop_results
from clon.errors import ClonError


def _rec(**kw):
    r = {"scene_id": 1, "image_id": 0, "category_id": 3, "score": 0.9, "bbox": [1.0, 2.0, 3.0, 4.0], "time": 0.5}
    r.update(kw)
    return r


def _tiny_dataset(root):
    """One scene, one 8x6 image with one GT instance, written by hand in the official layout."""
    sd = root / "test" / "000001"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (sd / sub).mkdir(parents=True)
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[..., 0] = 200  # red in RGB
    cv2.imwrite(str(sd / "rgb" / "000000.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(sd / "depth" / "000000.png"), np.full((6, 8), 1000, np.uint16))
    m = np.zeros((6, 8), np.uint8)
    m[1:4, 2:5] = 255
    cv2.imwrite(str(sd / "mask" / "000000_000000.png"), m)
    cv2.imwrite(str(sd / "mask_visib" / "000000_000000.png"), m)
    K = [500.0, 0, 4, 0, 500.0, 3, 0, 0, 1]
    (sd / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": K, "depth_scale": 0.1}}))
    (sd / "scene_gt.json").write_text(
        json.dumps({"0": [{"obj_id": 2, "cam_R_m2c": list(np.eye(3).ravel()), "cam_t_m2c": [0, 0, 100]}]})
    )
    info = {"bbox_obj": [2, 1, 3, 3], "bbox_visib": [2, 1, 3, 3], "px_count_all": 9, "px_count_valid": 9,
            "px_count_visib": 9, "visib_fract": 1.0}
    (sd / "scene_gt_info.json").write_text(json.dumps({"0": [info]}))
    (root / "test_targets_bop19.json").write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1}]))
    (root / "test_targets_bop24.json").write_text(json.dumps([{"scene_id": 1, "im_id": 0}]))
    (root / "models").mkdir()
    (root / "models" / "models_info.json").write_text(json.dumps({"2": {"diameter": 10.0}}))
    return root


def test_reader_loads_official_layout(tmp_path):
    ds = bop_dataset.BopDataset(_tiny_dataset(tmp_path / "toy"))
    assert ds.scene_ids() == [1]
    assert ds.image_ids(1) == [0]
    cam = ds.cam(1, 0)
    assert cam.K[0, 0] == 500.0 and cam.depth_scale == 0.1
    (g,) = ds.gt(1, 0)
    assert g.obj_id == 2 and g.t_mm[2] == 100 and g.bbox_obj == [2, 1, 3, 3] and g.visib_fract == 1.0
    np.testing.assert_allclose(ds.load_depth_mm(1, 0), 100.0)  # 1000 * 0.1 mm
    rgb = ds.load_rgb(1, 0)
    assert rgb.shape == (6, 8, 3) and rgb[0, 0, 0] == 200 and rgb[0, 0, 2] == 0  # RGB order, not BGR
    assert ds.load_mask(1, 0, 0).sum() == 9
    assert ds.target_images("bop19") == [(1, 0)] == ds.target_images("bop24")
    assert ds.targets("bop19")[0].obj_id == 2 and ds.targets("bop24")[0].obj_id is None
    assert ds.models_info()[2]["diameter"] == 10.0


def test_reader_names_file_and_field(tmp_path):
    root = _tiny_dataset(tmp_path / "toy")
    p = root / "test" / "000001" / "scene_gt.json"
    p.write_text(json.dumps({"0": [{"obj_id": 2, "cam_t_m2c": [0, 0, 1]}]}))
    with pytest.raises(bop_dataset.BopFormatError, match=r"scene_gt\.json: image 0 gt 0: missing field 'cam_R_m2c'"):
        bop_dataset.BopDataset(root).gt(1, 0)
    info = root / "test" / "000001" / "scene_gt_info.json"
    p.write_text(json.dumps({"0": [{"obj_id": 2, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}]}))
    info.write_text(json.dumps({"0": [{"bbox_obj": [0, 0, 1], "bbox_visib": [0, 0, 1, 1], "visib_fract": 1}]}))
    with pytest.raises(bop_dataset.BopFormatError, match=r"scene_gt_info\.json: image 0 gt 0: bbox_obj: expected 4"):
        bop_dataset.BopDataset(root).gt(1, 0)
    (root / "test" / "000001" / "scene_camera.json").write_text("{not json")
    with pytest.raises(bop_dataset.BopFormatError, match=r"scene_camera\.json: not valid JSON"):
        bop_dataset.BopDataset(root).cam(1, 0)
    (root / "test_targets_bop19.json").unlink()
    with pytest.raises(bop_dataset.BopFormatError, match=r"test_targets_bop19\.json: file not found"):
        bop_dataset.BopDataset(root).targets("bop19")
    assert issubclass(bop_dataset.BopFormatError, ClonError)


@pytest.mark.parametrize(
    "bad, msg",
    [
        (_rec(scene_id=1.0), "'scene_id' must be an int"),
        (_rec(image_id="0"), "'image_id' must be an int"),
        (_rec(category_id=True), "'category_id' must be an int"),
        (_rec(score=1), "'score' must be a finite float"),
        (_rec(score=float("nan")), "'score' must be a finite float"),
        (_rec(bbox=[1, 2, 3]), "'bbox' must be a list of 4"),
        (_rec(segmentation=[[1, 2, 3, 4]]), "'segmentation' must be RLE"),
        ({k: v for k, v in _rec().items() if k != "time"}, "missing field 'time'"),
    ],
)
def test_validate_results_rejects_with_offending_entry(bad, msg):
    with pytest.raises(bop_results.BopResultsError, match="results entry 1: " + msg.replace("[", r"\[")):
        bop_results.validate_results([_rec(), bad])


def test_validate_results_one_time_per_image():
    bop_results.validate_results([_rec(time=0.5), _rec(time=0.5004), _rec(image_id=1, time=2.0)])
    with pytest.raises(bop_results.BopResultsError, match="entry 1: 'time' 0.7 differs from 0.5 of entry 0 for scene 1 image 0"):
        bop_results.validate_results([_rec(time=0.5), _rec(time=0.7)])


def test_write_read_results_roundtrip_with_rle(tmp_path):
    m = np.zeros((6, 8), bool)
    m[2:5, 1:3] = True
    rle = bop_results.mask_to_rle(m)
    recs = [_rec(segmentation=rle), _rec(image_id=4, score=0.25, time=1.5)]
    path = bop_results.write_results(tmp_path / bop_results.results_filename("clon", "toy"), recs)
    assert path.name == "clon_toy-test.json"
    back = bop_results.read_results(path, validate=True)
    assert back == recs
    np.testing.assert_array_equal(bop_results.rle_to_mask(back[0]["segmentation"]), m)
    assert [p.name for p in tmp_path.iterdir()] == ["clon_toy-test.json"]  # no temp file left behind
    with pytest.raises(bop_results.BopResultsError, match="results entry 0: 'score'"):
        bop_results.write_results(tmp_path / "x.json", [_rec(score=np.float32(0.5))])
    assert not (tmp_path / "x.json").exists()
    with pytest.raises(bop_results.BopResultsError, match="'_' or '-'"):
        bop_results.results_filename("my_method", "toy")


def test_rle_string_counts_match_pycocotools():
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(0)
    for t in range(50):
        h, w = (int(v) for v in rng.integers(1, 40, 2))
        m = rng.random((h, w)) < rng.random()
        counts = bop_results.rle_string_counts(bop_results.mask_to_rle(m)["counts"])
        flat = m.flatten(order="F").astype(np.int8)
        edges = np.flatnonzero(np.diff(flat)) + 1
        runs = np.diff(np.concatenate([[0], edges, [flat.size]]))
        if flat[0]:
            runs = np.concatenate([[0], runs])  # COCO RLE starts with a run of zeros
        assert counts.tolist() == runs.tolist()
        rle = {"counts": bop_results.mask_to_rle(m)["counts"].encode(), "size": [h, w]}
        assert mask_utils.area(rle) == m.sum()


@pytest.mark.parametrize(
    "counts, msg",
    [
        ("8330l", "truncated"),  # the valid "8330l0" with its last character cut
        ("83 0l0", "character ' ' at offset 2 is outside"),
        ("8330l01", "covers 52 pixels, 'segmentation.size' [6, 8] has 48"),
        ("", "covers 0 pixels"),
        ("@", "run 0 has negative length -16"),
    ],
)
def test_validate_results_rejects_malformed_compressed_rle(counts, msg):
    good = {"counts": "8330l0", "size": [6, 8]}
    bop_results.validate_results([_rec(segmentation=good)])
    with pytest.raises(bop_results.BopResultsError, match=r"results entry 1: 'segmentation.counts'.*" + re.escape(msg)):
        bop_results.validate_results([_rec(segmentation=good), _rec(segmentation={"counts": counts, "size": [6, 8]})])


# ---------------------------------------------------------------------- image files: header before decode


@pytest.mark.parametrize("sub, load, msg", [
    ("depth/000000.png", lambda ds: ds.load_depth_mm(1, 0), r"depth/000000.png: PNG header declares 20000x20000 = 400.0 MP"),
    ("mask_visib/000000_000000.png", lambda ds: ds.load_mask(1, 0, 0), r"000000_000000.png: PNG header declares 20000x20000"),
    ("rgb/000000.png", lambda ds: ds.load_rgb(1, 0), r"rgb/000000.png: PNG header declares 20000x20000"),
])
def test_bop_images_declaring_20000x20000_are_refused_before_decoding(tmp_path, no_decode, sub, load, msg, header_only_png):
    """Old reader: cv2.imread first (4.1 GB and 14 s for a 778 KB depth PNG in `clon eval`)."""
    root = _tiny_dataset(tmp_path / "toy")
    (root / "test" / "000001" / sub).write_bytes(header_only_png(20000, 20000, colour=0, bits=16 if "depth" in sub else 8))
    with pytest.raises(bop_dataset.BopFormatError, match=msg):
        load(bop_dataset.BopDataset(root))


@pytest.mark.parametrize("sub, img, msg", [
    ("mask_visib/000000_000000.png", np.zeros((5, 8), np.uint8), r"mask is 8x5 px but the image is 8x6 px \(refused before decoding"),
    ("depth/000000.png", np.zeros((6, 9), np.uint16), r"depth is 9x6 px but the image is 8x6 px"),
    ("depth/000000.png", np.zeros((6, 8, 3), np.uint16), r"declares 3 channels \(expected 1 for a depth\)"),
    ("depth/000000.png", np.zeros((6, 8), np.uint8), "decodes to uint8"),
])
def test_bop_depth_and_masks_must_be_the_image_size(tmp_path, sub, img, msg):
    root = _tiny_dataset(tmp_path / "toy")
    cv2.imwrite(str(root / "test" / "000001" / sub), img)
    ds = bop_dataset.BopDataset(root)
    with pytest.raises(bop_dataset.BopFormatError, match=msg):
        ds.load_mask(1, 0, 0) if "mask" in sub else ds.load_depth_mm(1, 0)


def test_eval_and_oracle_refuse_a_mask_visib_of_the_wrong_size(tmp_path):
    """Old: the oracle raised RuntimeError('masks ... do not match the image') from inside the detector (a traceback)."""
    from clon.benchmarks.eval import evaluation as ev
    from clon.benchmarks.eval.oracle import BopGtProposals

    root = _tiny_dataset(tmp_path / "toy")
    m = np.zeros((12, 16), np.uint8)
    m[2:8, 4:10] = 255
    cv2.imwrite(str(root / "test" / "000001" / "mask_visib" / "000000_000000.png"), m)
    ds = bop_dataset.BopDataset(root)
    with pytest.raises(bop_dataset.BopFormatError, match=r"mask_visib/000000_000000.png: mask is 16x12 px but the image is 8x6 px"):
        ev.load_eval_set(ds, "bop19")
    with pytest.raises(bop_dataset.BopFormatError, match="mask is 16x12 px but the image is 8x6 px"):
        BopGtProposals(with_distractors=False).set_image(ds, 1, 0)


def test_eval_cli_with_oracle_and_a_wrong_size_mask_is_one_line(tmp_path, capsys):
    from clon.cli import main

    root = _tiny_dataset(tmp_path / "toy")
    cv2.imwrite(str(root / "test" / "000001" / "mask_visib" / "000000_000000.png"), np.zeros((3, 3), np.uint8))
    assert main(["eval", "--dataset", str(root), "--bundle", str(tmp_path / "none.clon"), "--oracle",
                 "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines() == [err.strip()] and "clon: error:" in err and "mask is 3x3 px but the image is 8x6 px" in err


@pytest.mark.parametrize("ds_value, msg", [
    ("0.1", "got '0.1'"),
    (True, "got True"),
    (0, "got 0"),
    (-0.1, "got -0.1"),
    (None, "got None"),
    ([0.1], r"got \[0.1\]"),
])
def test_scene_camera_depth_scale_must_be_a_positive_number(tmp_path, ds_value, msg):
    """Old: float("0.1") accepted a string; float(True) = 1.0 a bool."""
    raw = {"0": {"cam_K": [500.0, 0, 4, 0, 500.0, 3, 0, 0, 1], "depth_scale": ds_value}}
    with pytest.raises(bop_dataset.BopFormatError, match=r"scene_camera.json: image 0: depth_scale: expected a positive finite number, " + msg):
        bop_dataset.parse_scene_camera(raw, tmp_path / "scene_camera.json")


def test_scene_camera_non_finite_depth_scale_is_refused(tmp_path):
    for v in (float("inf"), float("nan")):
        raw = {"0": {"cam_K": [500.0, 0, 4, 0, 500.0, 3, 0, 0, 1], "depth_scale": v}}
        with pytest.raises(bop_dataset.BopFormatError, match="depth_scale: expected a positive finite number"):
            bop_dataset.parse_scene_camera(raw, tmp_path / "scene_camera.json")


@pytest.mark.parametrize("count", [-1, 0, 10**9, "3", True, 2.0])
def test_targets_inst_count_must_be_a_small_positive_integer(tmp_path, count):
    raw = [{"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": count}]
    with pytest.raises(bop_dataset.BopFormatError, match=r"targets.json: entry 0: inst_count: expected an integer from 1 to 1000"):
        bop_dataset.parse_targets(raw, tmp_path / "targets.json")
    ok = bop_dataset.parse_targets([{**raw[0], "inst_count": 3}], tmp_path / "targets.json")
    assert ok[0].inst_count == 3


def test_targets_obj_id_and_gt_info_pixel_counts_are_integers(tmp_path):
    with pytest.raises(bop_dataset.BopFormatError, match="entry 0: obj_id: expected an integer, got '2'"):
        bop_dataset.parse_targets([{"scene_id": 1, "im_id": 0, "obj_id": "2"}], tmp_path / "t.json")
    root = _tiny_dataset(tmp_path / "toy")
    info = root / "test" / "000001" / "scene_gt_info.json"
    raw = json.loads(info.read_text())
    raw["0"][0]["px_count_visib"] = "nine"
    info.write_text(json.dumps(raw))
    with pytest.raises(bop_dataset.BopFormatError, match="image 0 gt 0: px_count_visib: expected a non-negative integer, got 'nine'"):
        bop_dataset.BopDataset(root).gt(1, 0)
