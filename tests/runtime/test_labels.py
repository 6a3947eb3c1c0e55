"""Where detections came from, in every output: the calibration rule, Detections labels, overlay banner,
``clon detect``'s image ids, ``clon robot pick --bundle``'s label (no models needed)."""

from pathlib import Path

import numpy as np
import pytest

from clon.runtime.threshold_calibration import calibrated_threshold, calibration_record
from clon.runtime.config import ConfigError, DetectorConfig


@pytest.mark.parametrize("k", [1, 2.5, 7])
def test_calibrated_threshold_keeps_about_k_per_prompt(k):
    scores = np.random.default_rng(0).uniform(0.05, 0.45, (6, 50))  # random weights: nothing passes 0.5
    thr = calibrated_threshold(scores, k)
    assert (scores > 0.5).sum() == 0 and (scores > thr).sum() == round(k * 6)
    rec = calibration_record(scores, k)
    assert rec["threshold"] == thr and rec["kept_on_first_image"] == round(k * 6) and rec["prompts"] == 6


def test_calibrated_threshold_edges():
    s = np.array([[0.1, 0.2], [0.3, 0.4]])
    assert (s > calibrated_threshold(s, 0.0)).sum() == 0
    assert calibrated_threshold(s, 5) == 0.0
    with pytest.raises(ConfigError):
        calibrated_threshold(np.zeros(3), 1)


@pytest.mark.parametrize("bad", [0, -1, float("nan")])
def test_kept_per_prompt_must_be_positive(bad):
    with pytest.raises(ConfigError, match="kept_per_prompt"):
        DetectorConfig(kept_per_prompt=bad)
    assert DetectorConfig().kept_per_prompt is None and DetectorConfig().score_threshold == 0.5  # real weights: 0.5


def _dets(**kw):
    from clon.runtime.detections import Detections

    return Detections.empty((40, 60), **kw)


def test_detections_labels_and_overlay_banner():
    from clon.runtime.viz import banner_text, draw_overlay

    cal = {"kept_per_prompt": 10.0, "threshold": 0.4265}
    d = _dets(random_weights=True, calibration=cal)
    assert d.to_json()["source"] == "sam3" and d.to_json()["random_weights"] and d.to_json()["calibration"] == cal
    text = banner_text(d, "img")
    assert "RANDOM WEIGHTS" in text and "calibrated threshold 10/prompt" in text
    oracle = banner_text(_dets(source="proposal_source (OracleProposals)"))
    assert "ORACLE PROPOSALS" in oracle and "RANDOM" not in oracle and "calibrated" not in oracle
    assert banner_text(_dets()) == ""
    assert draw_overlay(np.zeros((40, 60, 3), np.uint8), d, "img").shape == (40, 60, 3)


def test_proposal_source_label():
    from clon.runtime.detector import proposal_source_label

    class OracleProposals:
        pass

    class Labelled:
        label = "oracle proposals"

    assert proposal_source_label(None) == "sam3"
    assert proposal_source_label(OracleProposals()) == "proposal_source (OracleProposals)"
    assert proposal_source_label(Labelled()) == "oracle proposals"


def test_image_ids_from_flag_or_numeric_names():
    from clon.runtime.cli import image_ids, meta_path

    assert image_ids([Path("000007.png")], None) == [7]
    assert image_ids([Path("shot.png")], 3) == [3]
    assert image_ids([Path("shot.png")], None) == [None]
    assert image_ids([Path("1.png"), Path("01.png")], None) == [None, None]  # ids must be distinct
    assert image_ids([Path("2.png"), Path("5.png")], 9) == [2, 5]  # --image-id is for a single image
    assert meta_path(Path("out/dets.json")) == Path("out/dets.meta.json")


def test_scene_camera_error_names_the_flag():
    from clon.runtime.inputs import InputError, parse_camera

    entry = {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}
    with pytest.raises(InputError, match="--image-id"):
        parse_camera({"0": entry, "1": entry}, "scene_camera.json")
    K, _ = parse_camera({"5": entry}, "scene_camera.json")  # a single entry needs no id
    assert K.shape == (3, 3)


def test_robot_bundle_label_says_random_weights():
    from clon.robot.pick import bundle_label

    assert "RANDOM WEIGHTS" in bundle_label("x.clon", True) and "RANDOM" not in bundle_label("x.clon", False)
