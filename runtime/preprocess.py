"""Image preprocessing of both models, without torch: one antialiased bilinear resize kernel, the SAM 3
image input and the CNOS crops of the DINOv3 descriptor.

Resize: the separable triangle-filter resample of PIL (``libImaging/Resample.c``) and torch
(``_upsample_bilinear2d_aa``, ``F.interpolate(mode="bilinear", antialias=True)``). Both processors
resize with antialiasing; ``cv2.INTER_LINEAR`` does not antialias when shrinking (off by up to 0.07
for SAM 3 inputs and 0.5 for DINOv3 crops after normalisation). The filter is applied as a band:
each output pixel reads only the input pixels under its filter (numba, no dense [out, in] matrix),
so the cost is linear in the input size for any aspect ratio.

SAM 3 (transformers ``image_processing_sam3.py``, ``Sam3ImageProcessor``): squash-resize to S x S on
uint8, rounded back to uint8 like the processor's uint8 path, ``/255``, ``(x - 0.5) / 0.5``.

CNOS crop (the same for scene proposals and rendered templates so they are comparable):

1. mask out the background: pixels outside the mask become black (the templates are rendered on
   black, so both sides see the object on the same background);
2. crop to the box (float xyxy -> integer pixels, floor/ceil, clipped to the image);
3. ``/255`` then scale the longest side to 224 with the antialiased resize — the operation of
   transformers' ``DINOv3ViTImageProcessor`` (rescale -> resize(antialias=True) -> normalise);
4. pad to 224 x 224 with black, centred (CNOS: top = (224 - h) // 2, left likewise);
5. ImageNet mean/std.

Patch validity (SAM-6D): the mask goes through the same crop/resize/pad; a 16 x 16 patch is valid
when its mean mask coverage is > 0.5.

Input images are validated once, by ``clon.runtime.inputs.check_rgb`` (the caller's job: the detector
does it per image); nothing here re-validates them.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from clon.artifacts.manifest import (
    DESCRIPTOR_SIZE, DescriptorPreprocessing, Sam3Preprocessing, load_json_member, parse_descriptor_prep,
)

PATCH_VALID_COVERAGE = 0.5  # SAM-6D: a patch counts when more than half of it is object


# ----------------------------------------------------------------------------------------------------
# The resize kernel
# ----------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def aa_band(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle-filter weights of one axis as a band: first input index ``start`` [out] (int64) and
    weights [out, k] (float32), ``start + k <= in_size``.

    PIL's ``precompute_coeffs`` (Resample.c) / torch's ``_compute_indices_weights_aa``: output pixel i
    is centred at ``(i + 0.5) * scale`` in input coordinates, support = max(scale, 1), weights
    ``tri((j - centre + 0.5) / support)`` over the input pixels in reach, renormalised to 1.
    """
    in_size, out_size = int(in_size), int(out_size)
    scale = in_size / out_size
    support = max(scale, 1.0)
    inv = 1.0 / support
    centre = scale * (np.arange(out_size, dtype=np.float64) + 0.5)
    lo = np.maximum((centre - support + 0.5).astype(np.int64), 0)  # astype truncates toward 0, like C's (int)
    hi = np.minimum((centre + support + 0.5).astype(np.int64), in_size)
    k = int(min(max(1, int((hi - lo).max())), in_size))
    start = np.minimum(lo, in_size - k)  # shift the window inside the image; the extra taps get weight 0
    j = start[:, None] + np.arange(k)[None, :]
    wts = np.clip(1.0 - np.abs((j - centre[:, None] + 0.5) * inv), 0.0, None)
    wts[(j < lo[:, None]) | (j >= hi[:, None])] = 0.0
    total = wts.sum(axis=1, keepdims=True)
    wts = np.divide(wts, total, out=np.zeros_like(wts), where=total > 0).astype(np.float32)
    start.setflags(write=False)
    wts.setflags(write=False)
    return start, wts


@numba.njit(cache=True, nogil=True)
def _resample_rows(img, start, band):
    """[H, M] (uint8 or float32) -> [out, M] float32: out[i] = sum_k band[i, k] * img[start[i] + k]."""
    out_n, k = band.shape
    m = img.shape[1]
    out = np.zeros((out_n, m), dtype=np.float32)
    for i in range(out_n):
        dst = out[i]
        for j in range(k):
            wgt = band[i, j]
            if wgt == 0.0:
                continue
            src = img[start[i] + j]
            for c in range(m):
                dst[c] += wgt * src[c]
    return out


@numba.njit(cache=True, nogil=True)
def _resample_cols(img, start, band):
    """[H, W, C] (uint8 or float32) -> [H, out, C] float32: out[:, o] = sum_k band[o, k] * img[:, start[o] + k]."""
    h, _, ch = img.shape
    out_n, k = band.shape
    out = np.empty((h, out_n, ch), dtype=np.float32)
    for y in range(h):
        row = img[y]
        for o in range(out_n):
            s = start[o]
            for c in range(ch):
                acc = np.float32(0.0)
                for j in range(k):
                    acc += band[o, j] * row[s + j, c]
                out[y, o, c] = acc
    return out


def resize_aa(img: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Antialiased bilinear resize of [H,W] or [H,W,C] (uint8 read directly, anything else as float32)
    to ``out_hw`` -> float32 [oh,ow] / [oh,ow,C], not rounded.

    Separable: rows then columns, or columns then rows when that reads fewer pixels (e.g. a 16 x 5000
    strip: shrink the long side first). Both orders give the same filter up to float32 rounding."""
    img = np.asarray(img)
    if img.dtype != np.uint8 and img.dtype != np.float32:
        img = img.astype(np.float32)
    h, w = img.shape[:2]
    c = img.shape[2] if img.ndim == 3 else 1
    oh, ow = int(out_hw[0]), int(out_hw[1])
    by, bx = aa_band(h, oh), aa_band(w, ow)
    ky, kx = by[1].shape[1], bx[1].shape[1]
    x = np.ascontiguousarray(img).reshape(h, w, c)
    if oh * w * ky + oh * ow * kx <= h * ow * kx + oh * ow * ky:
        out = _resample_cols(_resample_rows(x.reshape(h, w * c), *by).reshape(oh, w, c), *bx)
    else:
        out = _resample_rows(_resample_cols(x, *bx).reshape(h, ow * c), *by).reshape(oh, ow, c)
    return out[..., 0] if img.ndim == 2 else out


# ----------------------------------------------------------------------------------------------------
# SAM 3 image input
# ----------------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _quantise_normalise(x, mean, std):
    """[S,S,3] float32 resize -> [1,3,S,S] float32: rint and clip to uint8 levels (the processor's
    uint8 resize), then (v / 255 - mean) / std as one multiply-add."""
    s0, s1, ch = x.shape
    out = np.empty((1, ch, s0, s1), dtype=np.float32)
    for c in range(ch):
        a = np.float32(1.0 / (255.0 * std[c]))
        b = np.float32(-mean[c] / std[c])
        for y in range(s0):
            for xx in range(s1):
                v = min(max(np.rint(x[y, xx, c]), np.float32(0.0)), np.float32(255.0))
                out[0, c, y, xx] = v * a + b
    return out


def resize_uint8(rgb: np.ndarray, size: int) -> np.ndarray:
    """Checked RGB uint8 [H,W,3] -> [3,size,size] uint8 (the processor's uint8 antialiased resize)."""
    out = np.clip(np.rint(resize_aa(rgb, (size, size))), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def preprocess(rgb: np.ndarray, prep: Sam3Preprocessing = Sam3Preprocessing()) -> np.ndarray:
    """Checked RGB uint8 [H,W,3] (``clon.runtime.inputs.check_rgb``) -> pixel_values float32 [1,3,S,S]."""
    x = resize_aa(rgb, (prep.size, prep.size))
    return _quantise_normalise(x, np.asarray(prep.mean, np.float64), np.asarray(prep.std, np.float64))


# ----------------------------------------------------------------------------------------------------
# CNOS crop
# ----------------------------------------------------------------------------------------------------


def descriptor_prep_from_graph(session) -> DescriptorPreprocessing:
    """The descriptor graph's constants from its ONNX metadata (``clon.preprocessing``, written by the
    exporter), validated like the manifest's; defaults where the graph has none. Metadata that is there
    but unreadable (bad JSON, a key twice, nesting past the recursion limit) is a BundleError: crops of
    guessed sizes would give descriptors that silently match nothing."""
    try:
        raw = session.get_modelmeta().custom_metadata_map.get("clon.preprocessing")
    except RuntimeError:  # a session without ONNX metadata
        raw = None
    if not raw:
        return parse_descriptor_prep({}, "descriptor graph metadata")
    p = load_json_member(raw.encode("utf-8", "surrogatepass"), "descriptor graph", "metadata 'clon.preprocessing'")
    return parse_descriptor_prep(p, "descriptor graph metadata")


def crop_box(box_xyxy, image_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """Integer crop (x0, y0, x1, y1), x1/y1 exclusive: floor/ceil of the float box, clipped, >= 1 px."""
    h, w = image_hw
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise ValueError(f"crop box {box_xyxy} is not finite")
    x0 = min(max(int(math.floor(x0)), 0), w - 1)
    y0 = min(max(int(math.floor(y0)), 0), h - 1)
    x1 = max(min(int(math.ceil(x1)), w), x0 + 1)
    y1 = max(min(int(math.ceil(y1)), h), y0 + 1)
    return x0, y0, x1, y1


def scaled_size(h: int, w: int, size: int = DESCRIPTOR_SIZE) -> tuple[int, int]:
    """(h', w') with the longest side = size and the aspect ratio kept (each side >= 1)."""
    s = size / max(h, w)
    return (size if h >= w else max(1, int(round(h * s)))), (size if w >= h else max(1, int(round(w * s))))


def cnos_crop(rgb: np.ndarray, mask: np.ndarray, box_xyxy, prep: DescriptorPreprocessing = DescriptorPreprocessing()) -> tuple[np.ndarray, np.ndarray]:
    """One proposal -> (pixel_values f32 [3,S,S] normalised, patch_valid bool [(S/p)^2])."""
    x0, y0, x1, y1 = crop_box(box_xyxy, rgb.shape[:2])
    m = np.asarray(mask[y0:y1, x0:x1], dtype=np.float32)
    img = rgb[y0:y1, x0:x1].astype(np.float32) * (1.0 / 255.0) * m[..., None]
    oh, ow = scaled_size(y1 - y0, x1 - x0, prep.size)
    img = resize_aa(img, (oh, ow))
    m = resize_aa(m, (oh, ow))
    top, left = (prep.size - oh) // 2, (prep.size - ow) // 2
    canvas = np.zeros((prep.size, prep.size, 3), dtype=np.float32)
    canvas[top : top + oh, left : left + ow] = img
    mcanvas = np.zeros((prep.size, prep.size), dtype=np.float32)
    mcanvas[top : top + oh, left : left + ow] = m
    mean = np.asarray(prep.mean, dtype=np.float32)
    std = np.asarray(prep.std, dtype=np.float32)
    pixel_values = ((canvas - mean) / std).transpose(2, 0, 1)
    g = prep.grid
    cover = mcanvas[: g * prep.patch, : g * prep.patch].reshape(g, prep.patch, g, prep.patch).mean(axis=(1, 3))
    return np.ascontiguousarray(pixel_values), (cover > PATCH_VALID_COVERAGE).reshape(-1)


def prepare_crops(rgb: np.ndarray, masks: np.ndarray, boxes_xyxy: np.ndarray, prep: DescriptorPreprocessing = DescriptorPreprocessing()) -> tuple[np.ndarray, np.ndarray]:
    """All proposals -> (pixel_values [N,3,S,S], patch_valid [N,Np])."""
    n = len(masks)
    pv = np.zeros((n, 3, prep.size, prep.size), dtype=np.float32)
    valid = np.zeros((n, prep.grid * prep.grid), dtype=bool)
    for i in range(n):
        pv[i], valid[i] = cnos_crop(rgb, masks[i], boxes_xyxy[i], prep)
    return pv, valid
