"""Overlay PNG for people: mask outlines over a light veil, boxes, object names and scores.

Legible at any detection count: the mask fill lightens the pixels toward white instead of painting them
in the object's id colour, so every object keeps its own hue (a red mug stays red); the id colour is on
the mask outline, the box and the label. Labels are placed by :func:`label_layout` so that none hides
under the banner or overlaps another, and an empty result says "0 detections" on the image.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from clon.fileio import write_image_atomic

FILL_LIGHTEN = 0.3  # share of white mixed into mask pixels: keeps their hue, marks the region
OUTLINE_PX = 2
LABEL_SCALE = 0.45
LABEL_PAD = 2  # pixels around the label text
MAX_LABEL_CHARS = 40
FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX, without importing cv2 at module import

Rect = tuple[int, int, int, int]  # x0, y0, x1, y1 pixels, x1/y1 exclusive


def colour_for(obj_id: int) -> tuple[int, int, int]:
    """A stable, well-separated RGB colour per object id (golden-ratio hue steps)."""
    import colorsys

    h = (int(obj_id) * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.85, 1.0)
    return int(r * 255), int(g * 255), int(b * 255)


def banner_lines(text: str, width_px: int, scale: float = 0.5) -> list[str]:
    """``text`` wrapped at word boundaries into lines that fit ``width_px`` (Hershey simplex, ``scale``)."""
    import cv2

    lines: list[str] = []
    for word in text.split():
        trial = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width_px:
            lines[-1] = trial
        else:
            lines.append(word)
    return lines


def _banner_step(scale: float) -> tuple[int, int]:
    import cv2

    (_, th), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    return th, th + base + 4


def banner_rect(width: int, height: int, text: str, scale: float = 0.5) -> Rect | None:
    """The band ``draw_banner`` covers at the top of a ``width`` x ``height`` image (None: no text)."""
    lines = banner_lines(text, width - 12, scale)
    if not lines:
        return None
    _, step = _banner_step(scale)
    return 0, 0, int(width), min(int(height), step * len(lines) + 5)


def draw_banner(img: np.ndarray, text: str, scale: float = 0.5) -> np.ndarray:
    """White text on a dark band across the top, wrapped to the image width so no word is cut off."""
    import cv2

    lines = banner_lines(text, img.shape[1] - 12, scale)
    th, step = _banner_step(scale)
    cv2.rectangle(img, (0, 0), (img.shape[1] - 1, step * len(lines) + 4), (0, 0, 0), -1)
    for k, line in enumerate(lines):
        cv2.putText(img, line, (6, 4 + th + k * step), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def banner_text(dets, title: str | None = None) -> str:
    """The overlay's top line: title, then every label that applies (``Detections.labels``): RANDOM
    WEIGHTS, the calibrated SAM 3 threshold (K per prompt), a proposal source other than SAM 3."""
    parts = [title] if title else []
    source = str(getattr(dets, "source", "sam3"))
    if "oracle" in source.lower():
        parts.append("ORACLE PROPOSALS (ground-truth masks + distractors) - a pipeline check, not a result")
    elif source != "sam3":
        parts.append(f"proposals: {source}")
    if getattr(dets, "random_weights", False):
        parts.append("RANDOM WEIGHTS - detections are meaningless")
    cal = getattr(dets, "calibration", None)
    if cal:
        parts.append(f"calibrated threshold {cal['kept_per_prompt']:g}/prompt ({cal['threshold']:.3g})")
    return "  ".join(parts)


# ---- label layout (pure) -------------------------------------------------------------------------
def rects_overlap(a: Rect, b: Rect) -> bool:
    """Whether two x1/y1-exclusive rectangles share a pixel."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _free_positions(occupied: np.ndarray, w: int, h: int) -> np.ndarray:
    """bool [H-h+1, W-w+1]: top-left corners where a w x h rectangle covers no occupied pixel
    (summed-area table, so every position is tested at once)."""
    sat = np.zeros((occupied.shape[0] + 1, occupied.shape[1] + 1), np.int32)
    sat[1:, 1:] = occupied.cumsum(0, dtype=np.int32).cumsum(1, dtype=np.int32)
    covered = sat[h:, w:] - sat[:-h, w:] - sat[h:, :-w] + sat[:-h, :-w]
    return covered == 0


def _slide_down(x: int, y: int, w: int, h: int, y_end: int, placed: list[Rect]) -> tuple[int, int]:
    """The top-left spot inside a box, moved down past whatever is placed there (the banner over a box
    that starts at the top of the frame) while it stays inside the box (``y_end``)."""
    for _ in range(len(placed) + 1):
        hit = [p for p in placed if rects_overlap((x, y, x + w, y + h), p)]
        if not hit or max(p[3] for p in hit) + h > y_end:
            break
        y = max(p[3] for p in hit)
    return x, y


def label_layout(boxes_xyxy, sizes, image_wh: tuple[int, int], reserved=()) -> list[Rect | None]:
    """Where each label goes: a rectangle of ``sizes[i]`` (w, h) inside the image that overlaps no
    ``reserved`` rectangle (the banner, the footer note) and no label placed before it; labels are
    placed in the given order (best score first, so the best get the spots at their boxes).

    Preferred spots, in order: just above the box's top-left corner, inside it at the top-left (moved
    down past the banner or labels there), just below it, inside at the bottom-left; else the free spot nearest the box's top-left corner. None when
    no free spot is left anywhere (only for more labels than the image can hold)."""
    W, H = int(image_wh[0]), int(image_wh[1])
    placed: list[Rect] = [tuple(int(v) for v in r) for r in reserved]
    occupied = np.zeros((max(H, 0), max(W, 0)), bool)
    for r in placed:
        occupied[max(r[1], 0):max(r[3], 0), max(r[0], 0):max(r[2], 0)] = True
    out: list[Rect | None] = []
    for box, (w, h) in zip(boxes_xyxy, sizes):
        w, h = int(w), int(h)
        if w <= 0 or h <= 0 or w > W or h > H:
            out.append(None)
            continue
        x0, y0, x1, y1 = (int(round(float(v))) for v in box)
        x = min(max(x0, 0), W - w)
        spots = [(x, y0 - h), _slide_down(x, max(y0, 0), w, h, min(y1, H), placed), (x, y1), (x, y1 - h)]
        rect = next((c for c in ((sx, sy, sx + w, sy + h) for sx, sy in spots if 0 <= sy <= H - h)
                     if not any(rects_overlap(c, p) for p in placed)), None)
        if rect is None:
            free = _free_positions(occupied, w, h)
            ys, xs = np.nonzero(free)
            if len(ys):
                k = int(np.argmin((xs - x) ** 2 + (ys - (y0 - h)) ** 2))
                rect = (int(xs[k]), int(ys[k]), int(xs[k]) + w, int(ys[k]) + h)
        out.append(rect)
        if rect is not None:
            placed.append(rect)
            occupied[rect[1]:rect[3], rect[0]:rect[2]] = True
    return out


# ---- drawing -------------------------------------------------------------------------------------
def _label_text(name: str, score: float) -> str:
    name = str(name)
    if len(name) > MAX_LABEL_CHARS:
        name = name[: MAX_LABEL_CHARS - 2] + ".."
    return f"{name} {float(score):.2f}"


def _text_size(text: str) -> tuple[int, int, int]:
    import cv2

    (tw, th), base = cv2.getTextSize(text, FONT, LABEL_SCALE, 1)
    return tw + 2 * LABEL_PAD, th + base + 2 * LABEL_PAD, base


def _fit_text(text: str, width: int) -> str:
    """``text`` cut (with "..") until its label fits ``width`` pixels."""
    while len(text) > 3 and _text_size(text)[0] > width:
        text = text[:-3] + ".."
    return text


def fill_masks(rgb: np.ndarray, masks) -> np.ndarray:
    """``rgb`` with every mask pixel lightened toward white by ``FILL_LIGHTEN``: hue kept, region marked."""
    out = rgb.astype(np.float32)
    if masks is not None and len(masks):
        union = np.any(masks, axis=0)
        out[union] = out[union] * (1 - FILL_LIGHTEN) + 255.0 * FILL_LIGHTEN
    return out.clip(0, 255).astype(np.uint8)


def _footer(img: np.ndarray, text: str) -> Rect:
    """A dark note in the bottom-left corner; its rectangle is reserved from the label layout."""
    import cv2

    w, h, base = _text_size(text)
    H = img.shape[0]
    rect = (0, max(H - h, 0), min(w, img.shape[1]), H)
    cv2.rectangle(img, (rect[0], rect[1]), (rect[2] - 1, rect[3] - 1), (0, 0, 0), -1)
    cv2.putText(img, text, (LABEL_PAD, H - LABEL_PAD - base), FONT, LABEL_SCALE, (255, 255, 255), 1, cv2.LINE_AA)
    return rect


EMPTY_NOTE = "0 detections"
EMPTY_SCALE = 0.8


def empty_note_rect(width: int, height: int) -> Rect:
    """Where the "0 detections" note of an empty overlay goes: a dark box in the image centre."""
    import cv2

    (tw, th), base = cv2.getTextSize(EMPTY_NOTE, FONT, EMPTY_SCALE, 2)
    w, h = tw + 16, th + base + 16
    x0, y0 = max((width - w) // 2, 0), max((height - h) // 2, 0)
    return x0, y0, min(x0 + w, width), min(y0 + h, height)


def _empty_note(img: np.ndarray) -> None:
    import cv2

    x0, y0, x1, y1 = empty_note_rect(img.shape[1], img.shape[0])
    (_, th), base = cv2.getTextSize(EMPTY_NOTE, FONT, EMPTY_SCALE, 2)
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (0, 0, 0), -1)
    cv2.putText(img, EMPTY_NOTE, (x0 + 8, y0 + 8 + th), FONT, EMPTY_SCALE, (255, 255, 255), 2, cv2.LINE_AA)


def _connector(img: np.ndarray, label: Rect, box, col) -> None:
    """A thin line from a label placed away from its box to the nearest point of the box."""
    import cv2

    x0, y0, x1, y1 = (float(v) for v in box)
    cx, cy = (label[0] + label[2]) / 2, (label[1] + label[3]) / 2
    bx, by = min(max(cx, x0), x1), min(max(cy, y0), y1)
    lx, ly = min(max(bx, label[0]), label[2] - 1), min(max(by, label[1]), label[3] - 1)
    if abs(lx - bx) + abs(ly - by) > 3:
        cv2.line(img, (int(lx), int(ly)), (int(bx), int(by)), col, 1, cv2.LINE_AA)


def draw_overlay(rgb: np.ndarray, dets, title: str | None = None) -> np.ndarray:
    """RGB uint8 image with the detections drawn on it: lightened masks with id-coloured outlines and
    boxes (lowest score first, so the best is on top), the banner, a detection-count note, and one label
    per detection laid out by ``label_layout`` (best score first)."""
    import cv2

    img = np.ascontiguousarray(fill_masks(rgb, getattr(dets, "masks", None)))
    H, W = img.shape[:2]
    order = np.argsort(dets.scores, kind="stable")
    for i in order:
        col = colour_for(int(dets.object_ids[i]))
        if dets.masks is not None:
            contours, _ = cv2.findContours(np.ascontiguousarray(dets.masks[i], dtype=np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(img, contours, -1, col, OUTLINE_PX, cv2.LINE_AA)
        x0, y0, x1, y1 = (int(round(float(v))) for v in dets.boxes_xyxy[i])
        cv2.rectangle(img, (x0, y0), (max(x1 - 1, x0), max(y1 - 1, y0)), col, 1)
    reserved: list[Rect] = []
    banner = banner_text(dets, title)
    if banner:
        draw_banner(img, banner)
        reserved.append(banner_rect(W, H, banner))
    n = len(dets.scores)
    best = order[::-1]
    texts = [_fit_text(_label_text(dets.object_names[i], dets.scores[i]), W) for i in best]
    sizes = [_text_size(t)[:2] for t in texts]
    boxes = [dets.boxes_xyxy[i] for i in best]
    layout = label_layout(boxes, sizes, (W, H), reserved=reserved + [_footer_rect(img, n, 0)])
    if any(r is None for r in layout):  # the note will name the hidden labels: reserve its longer form
        layout = label_layout(boxes, sizes, (W, H), reserved=reserved + [_footer_rect(img, n, n)])
    hidden = sum(r is None for r in layout)
    if n:
        reserved.append(_footer(img, _footer_text(n, hidden)))
    else:
        _empty_note(img)
    for i, text, rect in zip(best, texts, layout):
        if rect is None:
            continue
        col = colour_for(int(dets.object_ids[i]))
        _connector(img, rect, dets.boxes_xyxy[i], col)
        cv2.rectangle(img, (rect[0], rect[1]), (rect[2] - 1, rect[3] - 1), col, -1)
        base = _text_size(text)[2]
        cv2.putText(img, text, (rect[0] + LABEL_PAD, rect[3] - LABEL_PAD - base), FONT, LABEL_SCALE, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img


def _footer_text(n: int, hidden: int = 0) -> str:
    text = f"{n} detection{'' if n == 1 else 's'}"
    return text + (f" ({hidden} labels not shown: no room)" if hidden else "")


def _footer_rect(img: np.ndarray, n: int, hidden: int) -> Rect:
    """The rectangle the footer note will take, reserved before the labels are placed (with ``hidden``
    = ``n``, the widest its "labels not shown" clause can be, so the note never grows over a label)."""
    w, h, _ = _text_size(_footer_text(n, hidden))
    H = img.shape[0]
    return 0, max(H - h, 0), min(w, img.shape[1]), H


def write_overlay(path: str | os.PathLike, rgb: np.ndarray, dets, title: str | None = None) -> Path:
    """Draw and write the overlay PNG atomically."""
    return write_image_atomic(path, draw_overlay(rgb, dets, title)[..., ::-1])
