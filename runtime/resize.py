"""Antialiased bilinear resize (the PIL / torch ``antialias=True`` algorithm) without torch.

Both model preprocessors shrink with it: the transformers processors resize with antialiasing, and
``cv2.INTER_LINEAR`` does not antialias when shrinking (off by up to 0.07 for SAM 3 inputs and 0.5
for DINOv3 crops, BRIEF sec. 8).
"""

from __future__ import annotations

import functools

import numba
import numpy as np




def aa_weights(in_size: int, out_size: int) -> np.ndarray:
    """[out, in] interpolation matrix of the triangle filter widened by the scale when shrinking.

    Same construction as PIL's ``ImagingResample`` / torch's ``_upsample_bilinear2d_aa``: output pixel
    i is centred at ``(i + 0.5) * scale`` in input coordinates, support = max(scale, 1), weights
    ``tri((j - centre + 0.5) / max(scale, 1))`` over the input pixels in reach, renormalised to 1.
    """
    scale = in_size / out_size
    support = max(scale, 1.0)
    inv = 1.0 / support
    w = np.zeros((out_size, in_size), dtype=np.float64)
    for i in range(out_size):
        centre = scale * (i + 0.5)
        lo = max(int(centre - support + 0.5), 0)
        hi = min(int(centre + support + 0.5), in_size)
        j = np.arange(lo, hi)
        k = np.clip(1.0 - np.abs((j - centre + 0.5) * inv), 0.0, None)
        s = k.sum()
        if s > 0:
            w[i, lo:hi] = k / s
    return w


@functools.lru_cache(maxsize=256)
def _aa_band(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The interpolation matrix as a band: first input index [out] and weights [out, k] (float32)."""
    w = aa_weights(in_size, out_size)
    nz = w > 0
    lo = np.where(nz.any(axis=1), nz.argmax(axis=1), 0).astype(np.int64)
    k = int(max(1, (nz.sum(axis=1)).max()))
    band = np.zeros((out_size, k), dtype=np.float32)
    for i in range(out_size):
        seg = w[i, lo[i] : lo[i] + k]
        band[i, : len(seg)] = seg
    lo.setflags(write=False)
    band.setflags(write=False)
    return lo, band


@numba.njit(cache=True, nogil=True)
def _resample_axis0(img, lo, band):
    """out[i] = sum_k band[i, k] * img[lo[i] + k] for a 2-D float32 array (rows resampled)."""
    out_n, k = band.shape
    n_in, m = img.shape
    out = np.zeros((out_n, m), dtype=np.float32)
    for i in range(out_n):
        for j in range(k):
            wgt = band[i, j]
            src = lo[i] + j
            if wgt == 0.0 or src >= n_in:
                continue
            for c in range(m):
                out[i, c] += wgt * img[src, c]
    return out


def resize_aa(img: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Antialiased bilinear resize of a float image [H,W] or [H,W,C] to ``out_hw`` (float32).

    Separable and banded (each output pixel reads only the inputs under its filter), numba-compiled.
    """
    img = np.asarray(img, dtype=np.float32)
    h, w = img.shape[:2]
    oh, ow = int(out_hw[0]), int(out_hw[1])
    c = img.shape[2] if img.ndim == 3 else 1
    lo_y, band_y = _aa_band(h, oh)
    lo_x, band_x = _aa_band(w, ow)
    rows = _resample_axis0(np.ascontiguousarray(img.reshape(h, w * c)), lo_y, band_y)  # [oh, W*C]
    cols = np.ascontiguousarray(rows.reshape(oh, w, c).transpose(1, 0, 2).reshape(w, oh * c))
    out = _resample_axis0(cols, lo_x, band_x).reshape(ow, oh, c).transpose(1, 0, 2)  # [oh, ow, C]
    out = np.ascontiguousarray(out)
    return out[..., 0] if img.ndim == 2 else out
