"""SAM 3 image preprocessing (torch-free) vs the processor's uint8 antialiased bilinear resize."""

from __future__ import annotations

import numpy as np
import pytest

from clon.runtime.sam3_preprocess import ImageInputError, Sam3Prep, preprocess, resize_uint8


def _content(h, w, seed=0):
    """Image-like content: gradients, sharp-edged blocks, texture and noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([255 * xx / w, 255 * yy / h, 128 + 100 * np.sin(xx / 3.0) * np.cos(yy / 5.0)], -1)
    img[h // 4 : h // 2, w // 3 : w // 2] = (250, 10, 120)
    img[::7] = 0
    return np.clip(img + rng.normal(0, 12, img.shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("hw,size", [((480, 640), 224), ((300, 200), 112), ((60, 90), 112), ((150, 150), 112)])
def test_resize_within_one_lsb_of_torch_uint8_antialias(hw, size):
    import torch
    import torch.nn.functional as F

    img = _content(*hw)
    ref = F.interpolate(torch.from_numpy(img).permute(2, 0, 1)[None], size=(size, size), mode="bilinear",
                        align_corners=False, antialias=True)[0].numpy()
    got = resize_uint8(img, size)
    assert got.shape == ref.shape == (3, size, size) and got.dtype == np.uint8
    diff = np.abs(got.astype(int) - ref.astype(int))
    assert diff.max() <= 1, diff.max()


def test_resize_within_one_lsb_of_pillow_and_cv2_linear_is_not():
    import cv2
    from PIL import Image

    img = _content(480, 640, seed=2)
    ref = np.asarray(Image.fromarray(img).resize((224, 224), Image.BILINEAR)).transpose(2, 0, 1)
    got = resize_uint8(img, 224)
    assert np.abs(got.astype(int) - ref.astype(int)).max() <= 1
    naive = cv2.resize(img, (224, 224), interpolation=cv2.INTER_LINEAR).transpose(2, 0, 1)
    assert np.abs(naive.astype(int) - ref.astype(int)).max() > 5  # why the explicit antialiased resize exists


def test_normalisation_and_layout():
    img = np.full((40, 50, 3), (0, 255, 51), np.uint8)
    px = preprocess(img, Sam3Prep(size=28))
    assert px.shape == (1, 3, 28, 28) and px.dtype == np.float32
    np.testing.assert_allclose(px[0, :, 5, 7], [-1.0, 1.0, 51 / 255 * 2 - 1], atol=1e-6)
    assert Sam3Prep.from_manifest({"preprocessing": {"sam3": {"size": 112}}}).size == 112
    assert Sam3Prep.from_manifest({}).size == 1008


def test_bad_images_are_refused():
    with pytest.raises(ImageInputError, match="uint8"):
        preprocess(np.zeros((10, 10, 3), np.float64))
    with pytest.raises(ImageInputError, match="shape"):
        preprocess(np.zeros((10, 10, 4), np.uint8))
    with pytest.raises(ImageInputError, match="2x2"):
        preprocess(np.zeros((1, 10, 3), np.uint8))
