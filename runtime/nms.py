"""Mask-IoU non-maximum suppression over pooled SAM 3 proposals (paper Sec. 3.2, NMS_{tau_iou}).

Proposals of all prompts are pooled and consolidated with greedy NMS on *mask* IoU: the highest
scoring mask survives, every lower one overlapping it with IoU > tau_iou is dropped. Box IoU would
merge an object with its neighbour in clutter; mask IoU does not.

``mask_nms`` is the numba kernel used at run time: masks are bit-packed (runtime/masks.py) and read as
64-bit words (64 pixels each, popcount), tight boxes and areas come from one pass that skips empty
words, and a pair is compared only inside
the overlap of the two boxes, so the cost follows the overlapping area, not N^2 H W.
``mask_nms_reference`` is the plain numpy definition (full IoU matrix); tests assert both return the
same keep list.

Conventions shared by both: order = descending score with ties broken by index (stable sort);
IoU of two masks with an empty union is 0; a pair is suppressed when IoU > tau_iou (strictly).
"""

from __future__ import annotations

import numba
import numpy as np

from clon.runtime.config import TAU_IOU
from clon.runtime.masks import PackedMasks

# (SAM 3 masks of one object from different phrases overlap at IoU ~0.8-0.95) and keeps touching
# neighbours apart (their mask IoU is ~0).


def _check_scores(scores, n: int) -> np.ndarray:
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (n,):
        raise ValueError(f"mask NMS: scores must be [N] = [{n}], got shape {scores.shape}")
    if not np.all(np.isfinite(scores)):
        raise ValueError("mask NMS: scores contain NaN or inf")
    return scores


def _check(masks: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    masks = np.asarray(masks)
    if masks.ndim != 3:
        raise ValueError(f"mask NMS: masks must be [N,H,W], got shape {masks.shape}")
    return masks.astype(bool, copy=False), _check_scores(scores, masks.shape[0])


def score_order(scores: np.ndarray) -> np.ndarray:
    """Descending score, ties by ascending index (the one order both implementations use)."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")


def mask_iou_matrix(masks: np.ndarray) -> np.ndarray:
    """Pairwise mask IoU [N,N] (float64); an empty union gives 0."""
    m = np.asarray(masks, dtype=bool).reshape(len(masks), -1).astype(np.float32)
    inter = (m @ m.T).astype(np.float64)
    area = m.sum(axis=1).astype(np.float64)
    union = area[:, None] + area[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def mask_nms_reference(masks: np.ndarray, scores: np.ndarray, tau_iou: float = TAU_IOU) -> np.ndarray:
    """Greedy mask NMS from the full IoU matrix (plain numpy; the definition the kernel must match)."""
    masks, scores = _check(masks, scores)
    n = len(scores)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    iou = mask_iou_matrix(masks)
    order = score_order(scores)
    suppressed = np.zeros(n, dtype=bool)
    keep = []
    for a, i in enumerate(order):
        if suppressed[i]:
            continue
        keep.append(i)
        rest = order[a + 1 :]
        suppressed[rest[iou[i, rest] > tau_iou]] = True
    return np.asarray(keep, dtype=np.int64)


_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)


@numba.njit(cache=True, nogil=True)
def _popcount(v):
    """Set bits of a uint64 (SWAR; numba has no portable popcount intrinsic)."""
    v = v - ((v >> np.uint64(1)) & _M1)
    v = (v & _M2) + ((v >> np.uint64(2)) & _M2)
    v = (v + (v >> np.uint64(4))) & _M4
    return (v * _H01) >> np.uint64(56)


@numba.njit(cache=True, nogil=True)
def _boxes_areas_kernel(words):
    """Tight boxes (y0, x0, y1, x1) and pixel counts from packed masks viewed as uint64 words
    [N,H,ceil(W/64)] (runtime/masks.py). Proposal masks are sparse: zero words (64 px) are skipped."""
    n, h, nw = words.shape
    boxes = np.zeros((n, 4), dtype=np.int64)
    areas = np.zeros(n, dtype=np.int64)
    one = np.uint64(1)
    for k in range(n):
        y0, x0, y1, x1, a = h, 64 * nw, -1, -1, 0
        for y in range(h):
            row_any = False
            for q in range(nw):
                v = words[k, y, q]
                if v == 0:
                    continue
                a += int(_popcount(v))
                row_any = True
                if 64 * q < x0:  # bit b of word q is pixel 64q + b
                    for b in range(64):
                        if (v >> np.uint64(b)) & one:
                            x0 = min(x0, 64 * q + b)
                            break
                if 64 * q + 63 > x1:
                    for b in range(63, -1, -1):
                        if (v >> np.uint64(b)) & one:
                            x1 = max(x1, 64 * q + b)
                            break
            if row_any:
                y0 = min(y0, y)
                y1 = y
        if a == 0:
            boxes[k, 2] = -1
            boxes[k, 3] = -1
        else:
            boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3] = y0, x0, y1, x1
        areas[k] = a
    return boxes, areas


@numba.njit(cache=True, nogil=True)
def _nms_kernel(words, order, boxes, areas, tau_iou):
    n = order.shape[0]
    suppressed = np.zeros(words.shape[0], dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    n_keep = 0
    for a in range(n):
        i = order[a]
        if suppressed[i]:
            continue
        keep[n_keep] = i
        n_keep += 1
        if areas[i] == 0:
            continue
        for b in range(a + 1, n):
            j = order[b]
            if suppressed[j] or areas[j] == 0:
                continue
            y0 = max(boxes[i, 0], boxes[j, 0])
            x0 = max(boxes[i, 1], boxes[j, 1])
            y1 = min(boxes[i, 2], boxes[j, 2])
            x1 = min(boxes[i, 3], boxes[j, 3])
            if y0 > y1 or x0 > x1:
                continue  # disjoint boxes: IoU 0, never suppressed (tau_iou >= 0)
            # every pixel set in both masks lies in both boxes, so the word-aligned overlap is exact
            inter = 0
            for y in range(y0, y1 + 1):
                for q in range(x0 // 64, x1 // 64 + 1):
                    inter += int(_popcount(words[i, y, q] & words[j, y, q]))
            union = areas[i] + areas[j] - inter
            if union > 0 and inter / union > tau_iou:
                suppressed[j] = True
    return keep[:n_keep]


def mask_boxes_areas(masks) -> tuple[np.ndarray, np.ndarray]:
    """Tight boxes int64 [N,4] as (y0, x0, y1, x1) (empty mask: y1 = x1 = -1) and areas [N] of bool or
    packed masks."""
    words = PackedMasks.pack(masks).words()
    return _boxes_areas_kernel(words)


def mask_nms(masks, scores: np.ndarray, tau_iou: float = TAU_IOU, min_area: int = 0) -> np.ndarray:
    """Greedy mask-IoU NMS (numba) over bool [N,H,W] or ``PackedMasks``. Returns kept indices in
    descending-score order. Masks under ``min_area`` pixels take no part (neither kept nor suppressing):
    the same as dropping them first, from the one areas pass NMS makes anyway."""
    if not 0.0 <= tau_iou <= 1.0:
        raise ValueError(f"mask NMS: tau_iou must be in [0, 1], got {tau_iou}")
    if not isinstance(masks, PackedMasks):
        masks, _ = _check(masks, scores)
    packed = PackedMasks.pack(masks)
    scores = _check_scores(scores, len(packed))
    if len(scores) == 0:
        return np.zeros(0, dtype=np.int64)
    words = packed.words()
    boxes, areas = _boxes_areas_kernel(words)
    order = score_order(scores).astype(np.int64)
    if min_area > 0:
        order = order[areas[order] >= min_area]
    return _nms_kernel(words, order, boxes, areas, float(tau_iou))
