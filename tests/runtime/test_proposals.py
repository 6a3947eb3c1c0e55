"""Sam3Proposer (torch-free) against Sam3Model.forward + the reference post-processing."""

from __future__ import annotations

import numpy as np
import pytest

from clon.runtime.proposals import ProposerError, Sam3Proposer, query_scores
from clon.runtime.inputs import InputError
from clon.artifacts.manifest import Sam3Preprocessing
from clon.runtime.preprocess import preprocess

PHRASES = ["object", "small object", "red metal screw with hex head", "cup", "blue plastic cup"]


def _image(h=90, w=130, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 2) % 256, (yy * 3) % 256, ((xx + yy) * 5) % 256], -1).astype(np.float64)
    img[20:60, 30:80] = (200, 40, 40)  # an object-ish block with sharp edges
    return np.clip(img + rng.normal(0, 10, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def proposer(tiny_sessions, tiny_export):
    from clon.runtime.text_encoder import TextEncoder

    feats, mask = TextEncoder(tiny_sessions["sam3_text"], tiny_export.tokenizer).embed(PHRASES)
    return Sam3Proposer(tiny_sessions["sam3_vision"], tiny_sessions["sam3_decoder"], tiny_sessions["sam3_mask"],
                        feats, mask, Sam3Preprocessing(size=112))


def _reference_forward(tiny_models, rgb):
    """Sam3Model.forward for every prompt on the same pixels (stock model, eager attention)."""
    import torch

    sam3 = tiny_models[0]
    enc = sam3.tokenizer.encode_batch(PHRASES)
    ids = torch.tensor([e.ids for e in enc])
    am = torch.tensor([e.attention_mask for e in enc])
    px = torch.from_numpy(preprocess(rgb, Sam3Preprocessing(size=112)))
    with torch.no_grad():
        return sam3.model(pixel_values=px.expand(len(PHRASES), -1, -1, -1), input_ids=ids, attention_mask=am)


def _reference_postprocess(out, hw, threshold):
    """The reference post-processing in torch: score > threshold, bilinear upsample, > 0, boxes to pixels."""
    import torch
    import torch.nn.functional as F

    scores = out.pred_logits.sigmoid() * out.presence_logits.sigmoid()
    h, w = hw
    res = []
    for p in range(scores.shape[0]):
        keep = scores[p] > threshold
        m = F.interpolate(out.pred_masks[p, keep][:, None], size=(h, w), mode="bilinear", align_corners=False)[:, 0] > 0
        b = out.pred_boxes[p, keep] * torch.tensor([w, h, w, h])
        res.append((m.numpy(), b.numpy(), scores[p, keep].numpy()))
    return res, scores.numpy()


def test_proposals_equal_the_reference_forward(proposer, tiny_models):
    rgb = _image()
    out = _reference_forward(tiny_models, rgb)
    _, all_scores = _reference_postprocess(out, rgb.shape[:2], 2.0)
    threshold = float(np.quantile(all_scores, 0.97))  # a few kept queries per prompt, not all
    ref, _ = _reference_postprocess(out, rgb.shape[:2], threshold)
    props, timings = proposer.propose(rgb, None, chunk_size=2, score_threshold=threshold)
    assert set(timings) >= {"preprocess", "image_encoder", "prompt_decoding", "mask_decoding", "mask_upsampling"}
    n_ref = sum(len(s) for _, _, s in ref)
    assert 0 < len(props) == n_ref
    assert proposer.last_info["kept_queries"] == n_ref and proposer.last_info["image_encodings"] == 1
    assert props.masks.shape == (n_ref, 90, 130)
    masks = props.masks.unpack()
    assert masks.shape == (n_ref, 90, 130) and masks.dtype == bool
    for p, (m, b, s) in enumerate(ref):
        sel = props.prompt_ids == p
        np.testing.assert_allclose(props.scores[sel], s, atol=1e-5)
        np.testing.assert_allclose(props.boxes_xyxy[sel], np.clip(b, 0, [130, 90, 130, 90]), atol=1e-3)
        if len(m):
            agree = (masks[sel] == m).mean()
            assert agree > 0.999, (p, agree)  # only pixels whose logit is ~0 may flip


def test_chunking_does_not_change_proposals(proposer):
    rgb = _image(seed=1)
    a, _ = proposer.propose(rgb, [4, 0, 2], chunk_size=1, score_threshold=0.3)
    b, _ = proposer.propose(rgb, [4, 0, 2], chunk_size=8, score_threshold=0.3)
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.prompt_ids, b.prompt_ids)
    np.testing.assert_allclose(a.scores, b.scores, atol=1e-5)
    assert (a.masks.unpack() != b.masks.unpack()).mean() < 1e-4


def test_no_hits_gives_empty_proposals_and_no_mask_calls(proposer):
    props, timings = proposer.propose(_image(), [0, 1], score_threshold=1.0)
    assert len(props) == 0 and props.masks.shape == (0, 90, 130)
    assert proposer.last_info["prompts_with_hits"] == 0 and timings["mask_decoding"] == 0.0


def test_added_prompt_is_decoded(proposer):
    n = proposer.num_prompts
    ids = proposer.add_prompts(proposer.prompt_features[:1] * 1.0, proposer.prompt_mask[:1])
    assert ids.tolist() == [n]
    a, _ = proposer.propose(_image(), [0], score_threshold=0.2)
    b, _ = proposer.propose(_image(), [n], score_threshold=0.2)
    np.testing.assert_allclose(a.scores, b.scores)
    with pytest.raises(ProposerError, match="expected"):
        proposer.add_prompts(np.zeros((1, 16, 256), np.float32), np.ones((1, 16)))


def test_bad_inputs_are_refused(proposer):
    with pytest.raises(ProposerError, match="out of range"):
        proposer.propose(_image(), [0, 99])
    with pytest.raises(InputError, match="uint8"):
        proposer.propose(_image().astype(np.float32))
    with pytest.raises(InputError, match=r"\[H,W,3\]"):
        proposer.propose(_image()[..., :2])


def test_checked_images_are_not_validated_again(proposer, monkeypatch):
    """``Detector.detect`` validates each image once and says so (``checked=True``)."""
    import clon.runtime.proposals as proposals

    calls = []
    real = proposals.check_rgb
    monkeypatch.setattr(proposals, "check_rgb", lambda rgb: calls.append(1) or real(rgb))
    a, _ = proposer.propose(_image(), [0], score_threshold=0.2, checked=True)
    assert calls == []
    b, _ = proposer.propose(_image(), [0], score_threshold=0.2)
    assert calls == [1]
    np.testing.assert_array_equal(a.scores, b.scores)


def test_query_scores_formula():
    s = query_scores(np.array([[0.0, 10.0]]), np.array([[0.0]]))
    np.testing.assert_allclose(s, [[0.25, 0.5 / (1 + np.exp(-10.0)) * 1.0]], rtol=1e-6)


def test_proposer_and_text_encoder_from_a_bundle(tmp_path, tiny_export):
    from clon.artifacts.bundle import read_bundle
    from clon.artifacts.manifest import ObjectEntry, PromptEntry
    from clon.export.pack import cue_record, write_packed
    from clon.export.toy_bundle import synthetic_object_arrays
    from clon.runtime.sessions import make_session
    from clon.runtime.text_encoder import TextEncoder

    feats, mask = TextEncoder(make_session(tiny_export.graphs["sam3_text"]), tiny_export.tokenizer).embed(PHRASES)
    arrays = synthetic_object_arrays(1, dim=8, n_patches=196, n_views=2, n_points=5)
    arrays.update(prompt_features=feats, prompt_mask=mask)
    path = write_packed(tmp_path / "b.clon", tiny_export.graphs, tiny_export.tokenizer, arrays, [ObjectEntry(1, "disc", 0)],
                        [PromptEntry(p) for p in PHRASES], cue_record(0.5, 0.1, 0.5),
                        model_info={"sam3": {"source": "random-tiny", "random_weights": True}},
                        preprocessing={"sam3": {"size": 112, "mean": [0.5] * 3, "std": [0.5] * 3}}, precision="fp32")
    bundle = read_bundle(path, cache_dir=tmp_path / "cache")
    prop = Sam3Proposer.from_bundle(bundle)
    assert prop.num_prompts == len(PHRASES) and prop.prep.size == 112
    f2, _ = TextEncoder.from_bundle(bundle).embed(PHRASES[:2])
    np.testing.assert_allclose(f2, feats[:2], atol=1e-6)
    props, _ = prop.propose(_image(), None, score_threshold=0.3)
    assert props.masks.shape[1:] == (90, 130)
