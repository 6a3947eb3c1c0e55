"""Overlays legible at any detection count: the label layout (a pure function of boxes, label sizes and
the banner) never overlaps the banner or another label, the mask fill keeps each object's hue, a mask
that covers the whole frame still shows its name and score, and an empty result says "0 detections"."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest

from clon.runtime.detections import Detections
from clon.runtime.viz import (banner_rect, banner_text, colour_for, draw_overlay, empty_note_rect, label_layout,
                              rects_overlap)

H, W = 240, 320


def _dets(masks, names=None, scores=None, ids=None, **kw) -> Detections:
    masks = np.asarray(masks, bool)
    n = len(masks)
    boxes = []
    for m in masks:
        ys, xs = np.nonzero(m)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    z = np.full(n, np.nan, np.float32)
    return Detections(boxes_xyxy=np.asarray(boxes, np.float32).reshape(-1, 4), masks=masks,
                      scores=np.asarray(scores if scores is not None else np.linspace(0.9, 0.3, n), np.float32),
                      object_ids=np.asarray(ids if ids is not None else np.arange(1, n + 1), np.int64),
                      object_names=list(names or [f"obj{i}" for i in range(n)]), s_sem=z, s_app=z, s_geo=z,
                      proposal_scores=z, prompt_ids=np.full(n, -1, np.int32), image_hw=masks.shape[1:], **kw)


def _box_mask(x0, y0, x1, y1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def _inside(r, w, h):
    return 0 <= r[0] < r[2] <= w and 0 <= r[1] < r[3] <= h


@pytest.mark.parametrize("n", [1, 5, 30, 60])
def test_label_layout_never_overlaps_the_banner_or_another_label(n):
    rng = np.random.default_rng(n)
    x0 = rng.integers(0, W - 40, n)
    y0 = rng.integers(0, H - 40, n)
    boxes = np.stack([x0, y0, x0 + rng.integers(5, 40, n), y0 + rng.integers(5, 40, n)], axis=1)
    sizes = [(int(w), 17) for w in rng.integers(40, 110, n)]
    banner = (0, 0, W, 40)
    rects = label_layout(boxes, sizes, (W, H), reserved=[banner])
    placed = [r for r in rects if r is not None]
    assert len(rects) == n
    # up to 30 labels (~40 % of the free pixels) all find a spot; 60 (~110 %) cannot all fit: the rest are left out
    assert len(placed) == n if n <= 30 else len(placed) >= 30
    for r, size in zip(rects, sizes):
        assert r is None or (_inside(r, W, H) and (r[2] - r[0], r[3] - r[1]) == size)
    for i, r in enumerate(placed):
        assert not rects_overlap(r, banner)
        assert not any(rects_overlap(r, q) for q in placed[i + 1:])


def test_label_layout_prefers_the_spot_above_the_box_and_gives_up_only_without_room():
    (r,) = label_layout([(100, 100, 150, 140)], [(60, 17)], (W, H))
    assert r == (100, 83, 160, 100)  # just above the box's top-left corner
    (r,) = label_layout([(100, 10, 150, 50)], [(60, 17)], (W, H), reserved=[(0, 0, W, 30)])
    assert r == (100, 10, 160, 27) or not rects_overlap(r, (0, 0, W, 30))
    full = label_layout([(0, 0, 10, 10)], [(60, 17)], (W, H), reserved=[(0, 0, W, H)])
    assert full == [None]  # no free pixel anywhere: the label is left out, never drawn over another


def test_whole_frame_mask_still_shows_its_name_and_score_below_the_banner():
    """A random-weight SAM 3 mask over the whole frame: its label goes just under the banner."""
    d = _dets([np.ones((H, W), bool)], names=["duck"], scores=[0.27], random_weights=True,
              calibration={"kept_per_prompt": 10.0, "threshold": 0.4265})
    text = banner_text(d, "000001_000000")
    band = banner_rect(W, H, text)
    assert band is not None and band[3] > 20  # wrapped over several lines at this width
    (r,) = label_layout(d.boxes_xyxy, [(70, 17)], (W, H), reserved=[band])
    assert r is not None and r[1] >= band[3] and r[1] - band[3] < 5
    img = draw_overlay(np.full((H, W, 3), 128, np.uint8), d, "000001_000000")
    label_px = img[band[3]:band[3] + 17, 0:70]
    assert (np.abs(label_px.astype(int) - colour_for(1)).sum(axis=2) < 30).mean() > 0.5  # the label box is drawn there


def test_drawn_labels_sit_outside_the_banner_and_apart(monkeypatch):
    """The pixels: every label's fill colour appears in its layout rectangle, and the banner band stays
    black-and-white (no label drawn into it), with many overlapping detections near the top."""
    import clon.runtime.viz as viz

    masks = [_box_mask(10 + 25 * k, 5 + 3 * k, 60 + 25 * k, 60 + 3 * k) for k in range(10)]
    d = _dets(masks, names=[f"o{k}" for k in range(10)], ids=list(range(1, 11)), random_weights=True)
    seen = {}
    real = viz.label_layout

    def spy(*a, **kw):
        seen["rects"] = real(*a, **kw)
        seen["reserved"] = kw["reserved"]
        return seen["rects"]

    monkeypatch.setattr(viz, "label_layout", spy)
    img = draw_overlay(np.full((H, W, 3), 128, np.uint8), d, "title")
    band = seen["reserved"][0]
    top = img[band[1]:band[3], band[0]:band[2]].astype(int)
    grey = np.abs(top - top.mean(axis=2, keepdims=True)).max(axis=2) < 12
    assert grey.all()  # only the banner's black band and white (anti-aliased) text: no coloured label in it
    rects = seen["rects"]
    assert all(r is not None for r in rects)
    for i, r in enumerate(rects):
        assert not rects_overlap(r, band) and not any(rects_overlap(r, q) for q in rects[i + 1:])
    best_first = np.argsort(d.scores, kind="stable")[::-1]
    for r, i in zip(rects, best_first):
        px = img[r[1]:r[3], r[0]:r[2]].astype(int)
        assert (np.abs(px - colour_for(int(d.object_ids[i]))).sum(axis=2) < 30).mean() > 0.4


@pytest.mark.parametrize("obj_id", [1, 2, 3, 4, 5, 7])
def test_mask_fill_keeps_the_object_hue(obj_id):
    """A pure red object stays red under the overlay, whatever the id colour (the old fill painted the
    id colour at 45 %: a red mug came out yellow-green)."""
    img = np.full((H, W, 3), 90, np.uint8)
    img[60:180, 80:240] = (255, 0, 0)
    d = _dets([_box_mask(80, 60, 240, 180)], ids=[obj_id])
    out = draw_overlay(img, d)
    inner = out[80:160, 100:220].reshape(-1, 3).astype(int)  # away from the outline and the label
    r, g, b = inner.T
    assert (r > g + 100).all() and (r > b + 100).all()
    hues = np.array([colorsys.rgb_to_hsv(*(p / 255.0))[0] for p in inner[::97]])
    assert np.all(np.minimum(hues, 1 - hues) < 0.01)  # hue within ~4 degrees of red
    assert not np.array_equal(out[80:160, 100:220], img[80:160, 100:220])  # the region is marked
    outline = out[60:62, 120:200].reshape(-1, 3).astype(int)
    assert (np.abs(outline - colour_for(obj_id)).sum(axis=1) < 60).mean() > 0.8  # the id colour is on the outline


def test_empty_overlay_says_zero_detections():
    img = np.full((H, W, 3), 200, np.uint8)
    out = draw_overlay(img, Detections.empty((H, W), random_weights=True), "img")
    x0, y0, x1, y1 = empty_note_rect(W, H)
    note = out[y0:y1, x0:x1].astype(int)
    assert (note.sum(axis=2) == 0).mean() > 0.5 and (note.min(axis=2) > 200).sum() > 50  # dark box, white text
    with_one = draw_overlay(img, _dets([_box_mask(10, 100, 40, 130)]))
    assert np.array_equal(with_one[y0:y1, x0:x1], img[y0:y1, x0:x1])  # no note when something was detected


def test_overlay_without_masks_draws_boxes_and_labels():
    """Detections from the client without masks (``masks`` None) still draw."""
    d = _dets([_box_mask(50, 60, 120, 150)])
    d.masks = None
    out = draw_overlay(np.full((H, W, 3), 128, np.uint8), d)
    assert out.shape == (H, W, 3) and tuple(out[100, 50]) == colour_for(1)
