"""Mask-IoU non-maximum suppression over pooled SAM 3 proposals (paper Sec. 3.2, NMS_{tau_iou}).

Proposals of all prompts are pooled and consolidated with greedy NMS on *mask* IoU: the highest
scoring mask survives, every lower one overlapping it with IoU > tau_iou is dropped. Box IoU would
merge an object with its neighbour in clutter; mask IoU does not.

``mask_nms`` is the numba kernel used at run time: it compares a pair only inside the overlap of the
two masks' tight boxes, so the cost is proportional to the overlapping area, not to N^2 H W.
``mask_nms_reference`` is the plain numpy definition (full IoU matrix); tests assert both return the
same keep list.

Conventions shared by both: order = descending score with ties broken by index (stable sort);
IoU of two masks with an empty union is 0; a pair is suppressed when IoU > tau_iou (strictly).
"""

from __future__ import annotations

import numba
import numpy as np

TAU_IOU = 0.5  # the paper gives no value; 0.5 merges the same object found by several prompts
# (SAM 3 masks of one object from different phrases overlap at IoU ~0.8-0.95) and keeps touching
# neighbours apart (their mask IoU is ~0).


def _check(masks: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    masks = np.asarray(masks)
    scores = np.asarray(scores, dtype=np.float64)
    if masks.ndim != 3:
        raise ValueError(f"mask NMS: masks must be [N,H,W], got shape {masks.shape}")
    if scores.shape != (masks.shape[0],):
        raise ValueError(f"mask NMS: scores must be [N] = [{masks.shape[0]}], got shape {scores.shape}")
    if not np.all(np.isfinite(scores)):
        raise ValueError("mask NMS: scores contain NaN or inf")
    return masks.astype(bool, copy=False), scores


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


def tight_boxes(masks: np.ndarray) -> np.ndarray:
    """Inclusive tight boxes [N,4] int64 (y0, x0, y1, x1) of bool masks; (0,0,-1,-1) for an empty mask."""
    masks = np.asarray(masks, dtype=bool)
    n = masks.shape[0]
    out = np.zeros((n, 4), dtype=np.int64)
    out[:, 2:] = -1
    rows = masks.any(axis=2)
    cols = masks.any(axis=1)
    for k in range(n):
        r = np.flatnonzero(rows[k])
        if r.size:
            c = np.flatnonzero(cols[k])
            out[k] = (r[0], c[0], r[-1], c[-1])
    return out


@numba.njit(cache=True, nogil=True)
def _nms_kernel(masks, order, boxes, areas, tau_iou):
    n = order.shape[0]
    suppressed = np.zeros(masks.shape[0], dtype=np.bool_)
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
            inter = 0
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    if masks[i, y, x] and masks[j, y, x]:
                        inter += 1
            union = areas[i] + areas[j] - inter
            if union > 0 and inter / union > tau_iou:
                suppressed[j] = True
    return keep[:n_keep]


def mask_nms(masks: np.ndarray, scores: np.ndarray, tau_iou: float = TAU_IOU) -> np.ndarray:
    """Greedy mask-IoU NMS (numba). Returns kept indices in descending-score order."""
    if not 0.0 <= tau_iou <= 1.0:
        raise ValueError(f"mask NMS: tau_iou must be in [0, 1], got {tau_iou}")
    masks, scores = _check(masks, scores)
    if len(scores) == 0:
        return np.zeros(0, dtype=np.int64)
    masks = np.ascontiguousarray(masks)
    areas = masks.reshape(len(masks), -1).sum(axis=1).astype(np.int64)
    return _nms_kernel(masks, score_order(scores).astype(np.int64), tight_boxes(masks), areas, float(tau_iou))
