"""Mask NMS (numba vs numpy reference) and each proposal-object score on hand-computed cases."""

import numpy as np
import pytest

from clon.runtime import scoring
from clon.runtime.masks import PackedMasks
from clon.runtime.nms import mask_boxes_areas, mask_iou_matrix, mask_nms, mask_nms_reference


def _random_masks(rng, n, h, w):
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        y0, x0 = rng.integers(0, h - 4), rng.integers(0, w - 4)
        y1, x1 = rng.integers(y0 + 1, h + 1), rng.integers(x0 + 1, w + 1)
        masks[i, y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0)) < rng.uniform(0.5, 1.0)
    return masks


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("tau", [0.0, 0.3, 0.5, 0.8])
@pytest.mark.parametrize("width", [64, 61, 130])  # 61, 130: not a whole number of 64-pixel words
def test_mask_nms_matches_numpy_reference(seed, tau, width):
    rng = np.random.default_rng(seed)
    masks = _random_masks(rng, 40, 48, width)
    masks[3] = False  # an empty mask
    masks[7] = masks[5]  # an exact duplicate (IoU 1)
    scores = rng.random(40).round(1)  # many ties -> exercises the tie order
    keep = mask_nms(masks, scores, tau)
    ref = mask_nms_reference(masks, scores, tau)
    assert keep.tolist() == ref.tolist()
    assert mask_nms(PackedMasks.pack(masks), scores, tau).tolist() == ref.tolist()  # what the detector passes
    # kept masks never overlap above tau
    iou = mask_iou_matrix(masks[keep])
    np.fill_diagonal(iou, 0)
    assert iou.max(initial=0) <= tau


@pytest.mark.parametrize("width", [45, 64, 200])
def test_word_kernel_boxes_and_areas_match_numpy(width):
    rng = np.random.default_rng(7)
    masks = _random_masks(rng, 12, 30, width)
    masks[2] = False
    masks[4, 10, width - 1] = True  # the last pixel of a row: the padded word's edge
    masks[5, :, 0] = True
    boxes, areas = mask_boxes_areas(masks)
    assert areas.tolist() == masks.reshape(12, -1).sum(axis=1).tolist()
    for k, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        want = [ys.min(), xs.min(), ys.max(), xs.max()] if len(ys) else [0, 0, -1, -1]
        assert boxes[k].tolist() == want


def test_mask_nms_refuses_scores_that_do_not_fit():
    m = np.zeros((3, 4, 4), bool)
    with pytest.raises(ValueError, match=r"scores must be \[N\] = \[3\]"):
        mask_nms(PackedMasks.pack(m), np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        mask_nms(m, np.array([0.1, np.nan, 0.2]))


def test_mask_nms_hand_case():
    m = np.zeros((3, 10, 10), bool)
    m[0, 0:5, 0:5] = True  # 25 px
    m[1, 0:5, 1:5] = True  # 20 px inside 0: IoU 0.8
    m[2, 5:10, 5:10] = True  # disjoint
    assert mask_nms(m, np.array([0.9, 0.95, 0.1]), 0.5).tolist() == [1, 2]
    assert mask_nms(m, np.array([0.9, 0.95, 0.1]), 0.85).tolist() == [1, 0, 2]
    assert mask_nms(np.zeros((0, 4, 4), bool), np.zeros(0)).tolist() == []


def test_semantic_score_top5_clamped():
    # one proposal, one object with 6 templates at known angles to the query
    q = np.array([[1.0, 0.0]])
    cos = np.array([1.0, 0.8, 0.6, 0.4, 0.2, -0.5])
    t = np.stack([cos, np.sqrt(1 - cos**2)], axis=1)[None]  # [1,6,2]
    s, best = scoring.semantic_scores(q, t)
    assert s[0, 0] == pytest.approx((1.0 + 0.8 + 0.6 + 0.4 + 0.2) / 5, abs=1e-6)
    assert best[0, 0] == 0
    # negative cosines clamp to 0: with only 2 templates (-0.5, 0.6) top-5 = mean over both
    s2, best2 = scoring.semantic_scores(q, t[:, [5, 2]])
    assert s2[0, 0] == pytest.approx(0.3, abs=1e-6)
    assert best2[0, 0] == 1


def test_appearance_score_hand_case():
    e = np.eye(3, dtype=np.float32)
    q = np.stack([e[0], e[1], e[2]])  # query patches x, y, z
    q_valid = np.array([True, True, False])
    t = np.stack([e[0], (e[1] + e[2]) / np.sqrt(2), e[2]])
    t_valid = np.array([True, True, False])
    # patch x matches t0 exactly (1), patch y best matches t1 with 1/sqrt2; z is invalid
    expected = (1 + 1 / np.sqrt(2)) / 2
    assert scoring.patch_match_score(q, q_valid, t, t_valid) == pytest.approx(expected, abs=1e-6)
    s = scoring.appearance_scores(q[None], q_valid[None], t[None, None], t_valid[None, None], np.zeros((1, 1), int))
    assert s[0, 0] == pytest.approx(expected, abs=1e-6)
    # no valid query patch -> 0; anti-aligned patches clamp to 0
    assert scoring.patch_match_score(q, np.zeros(3, bool), t, t_valid) == 0.0
    assert scoring.patch_match_score(-t, t_valid, t, t_valid) == 0.0


def test_appearance_uses_best_template_only():
    e = np.eye(2, dtype=np.float32)
    q = e[:1][None]  # [1,1,2] one patch along x
    t = np.stack([np.stack([e[1][None], e[0][None]])])  # [C=1,V=2,Np=1,2]: view0 = y, view1 = x
    valid = np.ones((1, 2, 1), bool)
    assert scoring.appearance_scores(q, np.ones((1, 1), bool), t, valid, np.array([[0]]))[0, 0] == pytest.approx(0.0)
    assert scoring.appearance_scores(q, np.ones((1, 1), bool), t, valid, np.array([[1]]))[0, 0] == pytest.approx(1.0)


def test_visible_ratio():
    e = np.eye(3, dtype=np.float32)
    # template patches x, y, z; query only sees x -> 1 of 3 template patches matched
    assert scoring.visible_ratio(e[:1], np.ones(1, bool), e, np.ones(3, bool)) == pytest.approx(1 / 3)


def test_depth_centroid_back_projection():
    K = np.array([[100.0, 0, 5], [0, 100.0, 5], [0, 0, 1]])
    depth = np.zeros((10, 10), np.float32)
    depth[5, 5] = 500  # on the principal point
    depth[5, 7] = 1000  # x = (7-5)*1000/100 = 20
    depth[2, 2] = np.nan
    m = np.zeros((2, 10, 10), bool)
    m[0, 5, 5] = m[0, 5, 7] = m[0, 2, 2] = True
    m[1, 0, 0] = True  # no valid depth
    t, ok = scoring.depth_centroids(m, depth, K)
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(t[0], [10.0, 0.0, 750.0])


def test_geometric_score_hand_case_and_per_pair_zero():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    # a flat 20x20 mm square at z=0 in the model frame, identity rotation, 500 mm away
    pts = np.array([[x, y, 0] for x in (-10, 10) for y in (-10, 10)], np.float32)
    R = np.eye(3)[None, None]  # [C=1,V=1]
    # projected: 50 +- 100*10/500 = [48, 52] in pixel-centre coordinates = [48.5, 52.5] in the
    # pixel-edge convention of proposal boxes
    t = np.array([[0, 0, 500.0], [0, 0, 500.0]])
    boxes = np.array([[48.5, 48.5, 52.5, 52.5], [49.5, 48.5, 53.5, 52.5]], np.float32)
    s = scoring.geometric_scores(boxes, t, np.array([True, True]), np.zeros((2, 1), int), R, pts[None], K, (100, 100))
    assert s[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert s[1, 0] == pytest.approx(12 / 20, abs=1e-6)  # overlap 3x4=12, union 16+16-12=20
    # a proposal far away scores 0 for itself only (no image-wide zeroing)
    boxes2 = np.array([[48.5, 48.5, 52.5, 52.5], [90, 90, 99, 99]], np.float32)
    s2 = scoring.geometric_scores(boxes2, t, np.array([True, True]), np.zeros((2, 1), int), R, pts[None], K, (100, 100))
    assert s2[0, 0] == pytest.approx(1.0, abs=1e-6) and s2[1, 0] == 0.0


def test_geometric_score_matches_the_mask_box_convention():
    """A perfectly posed model scores S_geo = 1 against the box of the mask it would produce.

    K has pixel centres at integers; a pixel is object when its centre is covered. A 25 x 25 mm square
    500 mm away (f = 100) spans [47.5, 52.5] around the principal point 50, so it covers the pixel
    centres 48..52 and its mask box (x1 exclusive) is [48, 53]. Without the half-pixel shift the
    projection [47.5, 52.5] scores only (4.5/5.5)^2 = 0.67.
    """
    from clon.runtime.descriptors import mask_boxes

    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    pts = np.array([[x, y, 0] for x in (-12.5, 12.5) for y in (-12.5, 12.5)], np.float32)
    t = np.array([[0, 0, 500.0]])
    u = np.arange(100)
    inside = (u >= 47.5) & (u <= 52.5)
    mask = (inside[:, None] & inside[None, :])[None]
    box = mask_boxes(mask)
    np.testing.assert_array_equal(box[0], [48, 48, 53, 53])
    s = scoring.geometric_scores(box, t, np.array([True]), np.zeros((1, 1), int), np.eye(3)[None, None], pts[None], K, (100, 100))
    assert s[0, 0] == pytest.approx(1.0, abs=1e-6)


def test_renormalised_weights_and_fusion():
    w = (0.6, 0.2, 0.2)
    avail = np.array([[True, True, True], [True, True, False], [False, False, True], [False, True, False]])
    wb = scoring.renormalised_weights(w, avail)
    np.testing.assert_allclose(wb[0], [0.6, 0.2, 0.2])
    np.testing.assert_allclose(wb[1], [0.75, 0.25, 0.0])
    np.testing.assert_allclose(wb[2], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(wb[3], [0.0, 1.0, 0.0])
    assert scoring.renormalised_weights((1, 0, 0), np.array([[False, True, True]])).sum() == 0
    s_sem = np.array([[0.5, 0.9]] * 4)
    s_app = np.array([[1.0, 0.0]] * 4)
    s_geo = np.array([[0.0, 0.1]] * 4)
    f = scoring.fuse(s_sem, s_app, s_geo, wb)
    np.testing.assert_allclose(f[1], [0.75 * 0.5 + 0.25, 0.75 * 0.9], rtol=1e-6)
    idx, score, keep = scoring.assign(f, tau_match=0.5)
    # row 0: 0.5 vs 0.56; row 1: 0.625 vs 0.675; row 2 (geometry only): 0 vs 0.1; row 3 (appearance only): 1 vs 0
    assert idx.tolist() == [1, 1, 1, 0]
    np.testing.assert_allclose(score, f.max(axis=1))
    assert keep.tolist() == (f.max(axis=1) > 0.5).tolist()


@pytest.mark.parametrize("seed", range(4))
def test_min_area_equals_dropping_small_masks_first(seed):
    rng = np.random.default_rng(seed)
    masks = _random_masks(rng, 40, 48, 61)
    masks[rng.integers(0, 40, 8)] = False
    for i in rng.integers(0, 40, 6):
        masks[i] = False
        masks[i, 3, 5:8] = True  # 3 px, below min_area: must neither be kept nor suppress another mask
    scores = rng.random(40)
    big = np.flatnonzero(masks.reshape(40, -1).sum(axis=1) >= 16)
    want = big[mask_nms_reference(masks[big], scores[big], 0.3)]
    assert mask_nms(masks, scores, 0.3, min_area=16).tolist() == want.tolist()
    assert mask_nms(masks, scores, 0.3, min_area=0).tolist() == mask_nms_reference(masks, scores, 0.3).tolist()
