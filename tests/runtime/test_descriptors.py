"""CNOS crop preprocessing vs the DINOv3 image processor's operations, patch validity, descriptor graph."""

from pathlib import Path

import numpy as np
import pytest

from clon.runtime.descriptors import DescriptorExtractor
from clon.artifacts.manifest import DescriptorPreprocessing
from clon.runtime.preprocess import cnos_crop, crop_box, resize_aa, scaled_size
from clon.runtime.sessions import make_session
from clon.export.toy_bundle import toy_dinov3_graph

LSB = 1.0 / 255.0


def _real_image() -> np.ndarray:
    """Real texture content: the duck texture photo shipped in the pybullet wheel."""
    import cv2
    import pybullet_data

    img = cv2.imread(str(Path(pybullet_data.getDataPath()) / "duckCM.png"), cv2.IMREAD_COLOR)
    assert img is not None
    return np.ascontiguousarray(img[..., ::-1])


def _processor_reference(crop_u8: np.ndarray, out_hw) -> np.ndarray:
    """What transformers' DINOv3ViTImageProcessor does (rescale -> resize(bilinear, antialias=True) ->
    normalise). Its torchvision backend calls torch's antialiased bilinear interpolate on the float
    tensor; torchvision itself does not import beside the CPU torch here, so we call that op directly."""
    torch = pytest.importorskip("torch", reason="the reference resize is torch's antialiased interpolate")
    x = torch.from_numpy(crop_u8.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
    y = torch.nn.functional.interpolate(x, size=tuple(out_hw), mode="bilinear", antialias=True, align_corners=False)
    return y[0].permute(1, 2, 0).numpy()


@pytest.mark.parametrize("box", [(10, 20, 400, 300), (100, 50, 160, 500), (0, 0, 512, 512), (300, 300, 330, 318)])
def test_crop_resize_matches_processor_within_1_lsb(box):
    rgb = _real_image()
    x0, y0, x1, y1 = crop_box(box, rgb.shape[:2])
    crop = rgb[y0:y1, x0:x1]
    out_hw = scaled_size(y1 - y0, x1 - x0, 224)
    ref = _processor_reference(crop, out_hw)
    ours = resize_aa(crop.astype(np.float32) / 255.0, out_hw)
    assert np.abs(ours - ref).max() < LSB
    # the full crop with an all-ones mask = that resize, padded black, ImageNet-normalised
    pv, valid = cnos_crop(rgb, np.ones(rgb.shape[:2], bool), box)
    prep = DescriptorPreprocessing()
    img = pv.transpose(1, 2, 0) * np.array(prep.std, np.float32) + np.array(prep.mean, np.float32)
    top, left = (224 - out_hw[0]) // 2, (224 - out_hw[1]) // 2
    assert np.abs(img[top : top + out_hw[0], left : left + out_hw[1]] - ref).max() < LSB
    assert np.abs(img[:top]).max(initial=0) < 1e-6 and np.abs(img[:, :left]).max(initial=0) < 1e-6


def test_crop_resize_antialiases_a_pixel_checkerboard():
    """Shrinking a 1-px checkerboard 480 -> 224 must average it to flat grey (the filter widened by the
    scale, as torch's ``_upsample_bilinear2d_aa`` / PIL's Resample.c do); a plain bilinear sample of it,
    as ``cv2.INTER_LINEAR`` takes, aliases into stripes."""
    board = (np.indices((480, 480)).sum(axis=0) % 2).astype(np.float32)
    ours = resize_aa(board, (224, 224))
    assert abs(float(ours.mean()) - 0.5) < 0.01 and float(ours.std()) < 0.05
    ref = _processor_reference(np.repeat((board * 255).astype(np.uint8)[..., None], 3, axis=2), (224, 224))[..., 0]
    assert np.abs(ours - ref).max() < LSB


def test_mask_out_background_and_patch_validity():
    rgb = np.full((224, 224, 3), 200, np.uint8)
    mask = np.zeros((224, 224), bool)
    mask[:, :112] = True  # left half: patch columns 0..6 valid, 7..13 not
    pv, valid = cnos_crop(rgb, mask, (0, 0, 224, 224))
    grid = valid.reshape(14, 14)
    assert grid[:, :7].all() and not grid[:, 7:].any()
    prep = DescriptorPreprocessing()
    img = pv.transpose(1, 2, 0) * np.array(prep.std, np.float32) + np.array(prep.mean, np.float32)
    np.testing.assert_allclose(img[:, :100], 200 / 255, atol=1e-5)
    np.testing.assert_allclose(img[:, 120:], 0.0, atol=1e-5)  # background is black like the templates
    # a wide box: longest side to 224, padded top/bottom
    pv2, valid2 = cnos_crop(rgb, np.ones((224, 224), bool), (0, 0, 200, 100))
    g2 = valid2.reshape(14, 14)
    assert g2[5:9].all() and not g2[:3].any() and not g2[-3:].any()


def test_descriptor_extractor_batches_and_shapes(tmp_path):
    graph = toy_dinov3_graph(tmp_path / "d.onnx", dim=24)
    rng = np.random.default_rng(0)
    rgb = _real_image()[:300, :400]
    masks = np.zeros((5, 300, 400), bool)
    boxes = np.zeros((5, 4), np.float32)
    for i in range(5):
        x0, y0 = rng.integers(0, 300), rng.integers(0, 200)
        masks[i, y0 : y0 + 80, x0 : x0 + 60] = True
        boxes[i] = (x0, y0, x0 + 60, y0 + 80)
    ext = DescriptorExtractor(make_session(graph), batch_size=2)
    cls_tok, patches, valid = ext.describe(rgb, masks, boxes)
    assert cls_tok.shape == (5, 24) and patches.shape == (5, 196, 24) and valid.shape == (5, 196)
    assert set(ext.last_timings) == {"crops", "descriptor"}
    one = DescriptorExtractor(make_session(graph), batch_size=16)
    c1, p1, v1 = one.describe(rgb, masks[2:3], boxes[2:3])
    np.testing.assert_allclose(c1[0], cls_tok[2], atol=1e-5)
    np.testing.assert_array_equal(v1[0], valid[2])
    assert ext.prep == DescriptorPreprocessing()  # read back from the graph metadata
