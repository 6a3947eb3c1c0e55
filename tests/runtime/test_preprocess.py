"""SAM 3 image preprocessing and the shared resize kernel (torch-free) vs torch's / PIL's antialiased
bilinear resize and the former dense-matrix path (``clon.benchmarks.latency.micro``, the reference)."""

from __future__ import annotations

import numpy as np
import pytest

from clon.benchmarks.latency.micro import aa_weights_dense, preprocess_dense, resize_uint8_dense, synthetic_frame
from clon.runtime.inputs import InputError
from clon.artifacts.manifest import Sam3Preprocessing
from clon.runtime.preprocess import aa_band, preprocess, resize_aa, resize_uint8

STEP = 2.0 / 255.0  # one 8-bit level after SAM 3's (x/255 - 0.5) / 0.5


def _content(h, w, seed=0):
    return synthetic_frame(h, w, seed)


@pytest.mark.parametrize("hw,size", [((480, 640), 224), ((300, 200), 112), ((60, 90), 112), ((150, 150), 112),
                                     ((16, 500), 112), ((500, 16), 112)])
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


@pytest.mark.parametrize("n_in,n_out", [(1080, 1008), (3840, 1008), (16, 1008), (5000, 1008), (7, 3), (1, 4), (224, 224)])
def test_band_is_the_dense_matrix(n_in, n_out):
    start, band = aa_band(n_in, n_out)
    dense = np.zeros((n_out, n_in))
    for i in range(n_out):
        dense[i, start[i] : start[i] + band.shape[1]] = band[i]
    assert (start >= 0).all() and (start + band.shape[1] <= n_in).all()
    np.testing.assert_allclose(dense, aa_weights_dense(n_in, n_out), atol=1e-7)


@pytest.mark.parametrize("hw", [(480, 640), (1080, 1920), (16, 5000), (5000, 16), (37, 23)])
def test_preprocess_matches_the_dense_path_within_one_step(hw):
    img = _content(*hw, seed=3)
    size = 1008 if hw != (37, 23) else 64
    got = preprocess(img, Sam3Preprocessing(size=size))
    ref = preprocess_dense(img, size)
    assert got.shape == ref.shape == (1, 3, size, size) and got.dtype == np.float32
    diff = np.abs(got - ref)
    assert diff.max() <= STEP + 1e-6, diff.max() / STEP
    assert (diff > 1e-5).mean() < 0.01  # rounding ties only, not a different filter
    if hw == (480, 640):
        assert np.abs(resize_uint8(img, 96).astype(int) - resize_uint8_dense(img, 96).astype(int)).max() <= 1


def test_float_and_uint8_inputs_give_the_same_resize():
    img = _content(90, 130, seed=4)
    a = resize_aa(img, (40, 70))
    b = resize_aa(img.astype(np.float32), (40, 70))
    c = resize_aa(img.astype(np.float64)[..., 1], (40, 70))
    assert a.dtype == b.dtype == c.dtype == np.float32 and a.shape == (40, 70, 3) and c.shape == (40, 70)
    np.testing.assert_allclose(a, b, atol=1e-3)
    np.testing.assert_allclose(c, b[..., 1], atol=1e-3)


def test_band_width_follows_the_filter_not_the_image():
    """Work per output pixel is the filter's reach (~2 x scale + 2 taps), never the input size: no dense
    [out, in] matrix for any frame (speed itself is reported by ``clon micro --preprocess``)."""
    for n_in in (16, 480, 1080, 1920, 3840, 5000):
        _, band = aa_band(n_in, 1008)
        assert band.shape == (1008, band.shape[1]) and band.shape[1] <= 2 * max(n_in / 1008, 1.0) + 2, (n_in, band.shape)
    for hw in ((16, 5000), (5000, 16)):  # extreme strips still give full-size, finite pixel values
        px = preprocess(_content(*hw))
        assert px.shape == (1, 3, 1008, 1008) and np.isfinite(px).all() and np.abs(px).max() <= 1.0 + 1e-6


def test_normalisation_and_layout():
    img = np.full((40, 50, 3), (0, 255, 51), np.uint8)
    px = preprocess(img, Sam3Preprocessing(size=28))
    assert px.shape == (1, 3, 28, 28) and px.dtype == np.float32
    np.testing.assert_allclose(px[0, :, 5, 7], [-1.0, 1.0, 51 / 255 * 2 - 1], atol=1e-6)
    px = preprocess(img, Sam3Preprocessing(size=28, mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225)))
    np.testing.assert_allclose(px[0, :, 5, 7], [(0 - 0.485) / 0.229, (1 - 0.456) / 0.224, (51 / 255 - 0.406) / 0.225], atol=1e-5)


def test_one_validator_for_images():
    """Images are checked by ``clon.runtime.inputs.check_rgb`` only; the old second validator is gone."""
    import importlib.util

    import clon.runtime.preprocess as pp

    assert importlib.util.find_spec("clon.runtime.sam3_preprocess") is None
    assert importlib.util.find_spec("clon.runtime.resize") is None
    assert not hasattr(pp, "check_rgb") and not hasattr(pp, "ImageInputError")
    from clon.runtime.inputs import check_rgb

    with pytest.raises(InputError, match="uint8"):
        check_rgb(np.zeros((20, 20, 3), np.float64))


def test_clon_micro_preprocess_reports_the_dense_reference(capsys, tmp_path):
    import json

    from clon.cli import main

    out = tmp_path / "micro.json"
    assert main(["micro", "--preprocess", "--frames", "60x40,8x200", "--repeats", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "dense reference" in text and "60x40 -> 1008^2" in text and "8x200 -> 1008^2" in text
    rows = json.loads(out.read_text())["preprocess"]
    assert [r["image_hw"] for r in rows] == [[40, 60], [200, 8]]
    assert all(r["max_diff_steps"] <= 1.0 + 1e-3 and r["speedup"] > 0 for r in rows)
    assert main(["micro", "--preprocess", "--frames", "60by40"]) == 2


class _MetaSession:
    """The metadata getter of an onnxruntime session, holding a crafted ``clon.preprocessing`` entry."""

    def __init__(self, raw):
        from clon.runtime.session_types import ModelMeta

        self._meta = ModelMeta({} if raw is None else {"clon.preprocessing": raw})

    def get_modelmeta(self):
        return self._meta


@pytest.mark.parametrize("raw,match", [
    ('{"size": 32, "patch": 16, "size": 64}', r"metadata 'clon.preprocessing' is not valid JSON \(duplicate key 'size'\)"),
    ("[" * 100_000, r"metadata 'clon.preprocessing' is not valid JSON \(.*recursion"),
    ("{not json", "metadata 'clon.preprocessing' is not valid JSON"),
    ('{"size": 1' + "0" * 400 + "}", r"'preprocessing.dinov3.size': expected an integer in \[16, 1024\]"),
])
def test_crafted_descriptor_graph_metadata_is_a_named_error(raw, match):
    """The metadata was parsed with plain json: a duplicate key meant the last one, deep nesting raised
    RecursionError, and bad JSON silently fell back to the default crop."""
    from clon.artifacts.manifest import BundleError
    from clon.runtime.preprocess import descriptor_prep_from_graph

    with pytest.raises(BundleError, match=match):
        descriptor_prep_from_graph(_MetaSession(raw))


def test_descriptor_graph_metadata_is_read_or_defaulted():
    from clon.runtime.preprocess import descriptor_prep_from_graph

    assert descriptor_prep_from_graph(_MetaSession('{"size": 32, "patch": 16}')).grid == 2
    assert descriptor_prep_from_graph(_MetaSession(None)).size == 224
