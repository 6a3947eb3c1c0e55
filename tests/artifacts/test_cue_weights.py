"""Cue statistics and weights (clon.artifacts.cue_weights) against the paper's table and basic properties."""

import math

import numpy as np
import pytest

from clon.artifacts import cue_weights as cues

# Paper appendix table: set, s_dis, e_app, g_dis, w_sem, w_app, w_geo
PAPER_TABLE = [
    ("LM-O", 0.553, 0.220, 0.505, 0.598, 0.220, 0.182),
    ("T-LESS", 0.098, 0.093, 0.182, 0.560, 0.093, 0.347),
    ("TUD-L", 0.588, 0.190, 0.758, 0.567, 0.190, 0.244),
    ("IC-BIN", 0.766, 0.262, 0.523, 1.000, 0.000, 0.000),
    ("ITODD", 0.240, 0.092, 0.438, 0.565, 0.092, 0.343),
    ("HB", 0.385, 0.212, 0.359, 0.601, 0.212, 0.187),
    ("YCB-V", 0.391, 0.227, 0.408, 0.573, 0.227, 0.200),
]


@pytest.mark.parametrize("row", PAPER_TABLE, ids=[r[0] for r in PAPER_TABLE])
def test_cue_weights_reproduce_paper_table(row):
    _, s, e, g, ws, wa, wg = row
    w = cues.cue_weights(s, e, g)
    assert abs(w.w_sem - ws) <= 0.002
    assert abs(w.w_app - wa) <= 0.002
    assert abs(w.w_geo - wg) <= 0.002
    assert math.isclose(sum(w.as_tuple()), 1.0, abs_tol=1e-12)


def test_texture_gate_is_strict_greater():
    assert cues.cue_weights(0.5, cues.TAU_APP, 0.5).w_app == pytest.approx(cues.TAU_APP)
    assert cues.cue_weights(0.5, cues.TAU_APP + 1e-9, 0.5).as_tuple() == (1.0, 0.0, 0.0)


def test_cue_weights_rejects_bad_values():
    with pytest.raises(ValueError, match="e_app"):
        cues.cue_weights(0.5, 1.5, 0.5)
    with pytest.raises(ValueError, match="g_dis"):
        cues.cue_weights(0.5, 0.1, float("nan"))


def _square_mask(h=64, w=64, r=20):
    m = np.zeros((h, w), bool)
    m[h // 2 - r : h // 2 + r, w // 2 - r : w // 2 + r] = True
    return m


def test_hs_entropy_constant_colour_is_zero_and_grows_with_texture():
    mask = _square_mask()
    flat = np.zeros((64, 64, 3), np.uint8)
    flat[...] = (200, 180, 20)
    assert cues.hs_entropy(flat, mask) == pytest.approx(0.0, abs=1e-12)

    rng = np.random.default_rng(0)
    two = flat.copy()
    two[:, ::2] = (20, 60, 220)  # two colours, half each -> 1 bit
    e_two = cues.hs_entropy(two, mask)
    assert e_two == pytest.approx(1.0 / math.log2(cues.N_BINS), rel=1e-9)

    noisy = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    e_noisy = cues.hs_entropy(noisy, mask)
    assert 0.0 < e_two < e_noisy <= 1.0
    # background pixels must not count: texture outside the mask changes nothing
    flat_bg = flat.copy()
    flat_bg[~mask] = noisy[~mask]
    assert cues.hs_entropy(flat_bg, mask) == pytest.approx(0.0, abs=1e-12)


def test_hs_entropy_matches_numpy_reference():
    import cv2

    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, size=(40, 50, 3), dtype=np.uint8)
    mask = rng.random((40, 50)) > 0.3
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hist = np.zeros((180, 256))
    np.add.at(hist, (hsv[..., 0][mask], hsv[..., 1][mask]), 1)
    p = hist[hist > 0] / mask.sum()
    ref = -(p * np.log2(p)).sum() / math.log2(180 * 256)
    assert cues.hs_entropy(rgb, mask) == pytest.approx(ref, rel=1e-12)


def test_hs_entropy_empty_mask_is_zero_and_e_app_rejects_it():
    rgb = np.full((8, 8, 3), 100, np.uint8)
    assert cues.hs_entropy(rgb, np.zeros((8, 8), bool)) == 0.0
    with pytest.raises(ValueError, match="empty mask"):
        cues.e_app([(rgb[None], np.zeros((1, 8, 8), bool))])


def test_e_app_is_mean_over_objects_and_views():
    mask = _square_mask()
    flat = np.full((64, 64, 3), (10, 200, 30), np.uint8)
    two = flat.copy()
    two[:, ::2] = (200, 10, 30)
    obj_a = (np.stack([flat, two]), np.stack([mask, mask]))
    obj_b = (two[None], mask[None])
    e_two = cues.hs_entropy(two, mask)
    assert cues.e_app([obj_a, obj_b]) == pytest.approx((0 + e_two + e_two) / 3)


def test_iou3d_and_g_dis():
    assert cues.iou3d_centre_aligned([1, 2, 3], [1, 2, 3]) == pytest.approx(1.0)
    assert cues.iou3d_centre_aligned([2, 2, 2], [1, 1, 1]) == pytest.approx(1 / 8)
    assert cues.iou3d_centre_aligned([2, 1, 1], [1, 2, 1]) == pytest.approx(1 / 3)
    assert cues.g_dis([[10, 20, 30], [10, 20, 30], [10, 20, 30]]) == pytest.approx(0.0)
    # nearest neighbour per object: a<->b IoU 1/8, c is far from both (IoU with a = 1/1000)
    sizes = [[2, 2, 2], [1, 1, 1], [20, 20, 20]]
    assert cues.g_dis(sizes) == pytest.approx(1 - (1 / 8 + 1 / 8 + 1 / 1000) / 3)
    with pytest.raises(ValueError):
        cues.iou3d_centre_aligned([0, 1, 1], [1, 1, 1])


def test_s_dis_cosine_nearest_neighbour():
    assert cues.s_dis([[1, 0], [2, 0]]) == pytest.approx(0.0)
    assert cues.s_dis([[1, 0], [0, 3]]) == pytest.approx(1.0)
    protos = np.array([[1.0, 0, 0], [1.0, 1.0, 0], [0, 0, 1.0]])
    c = 1 / math.sqrt(2)
    assert cues.s_dis(protos) == pytest.approx(1 - (c + c + 0.0) / 3)  # c is orthogonal to both
    with pytest.raises(ValueError, match="zero norm"):
        cues.s_dis([[0, 0], [1, 0]])


def test_single_object_set_is_defined():
    assert cues.s_dis([[0.3, 0.4]]) == cues.SINGLE_OBJECT_DIS
    assert cues.g_dis([[1, 2, 3]]) == cues.SINGLE_OBJECT_DIS
    w = cues.cue_weights(cues.s_dis([[1, 0]]), 0.1, cues.g_dis([[1, 1, 1]]))
    assert w.w_sem == pytest.approx(0.9 * 0.75, abs=1e-6)
