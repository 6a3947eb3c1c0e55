"""Object-set cue statistics and the fixed cue weights (paper Sec. 3.1, appendix B) — torch-free.

Where the cue weights are computed: here. Onboarding calls :func:`e_app` and :func:`g_dis` on the
rendered templates / model boxes; the exporter calls :func:`s_dis` on the DINOv3 class-token
prototypes and then :func:`cue_weights`; the runtime only reads the three numbers back.

Formulas (paper):

* ``H(I) = -(1/log2 N_B) sum p log2 p`` over the joint (hue, saturation) histogram of the object
  pixels of one template, N_B = 180 x 256 bins (OpenCV HSV: H in [0,180), S in [0,256)), zeros omitted.
  ``e_app`` = mean of H over all objects and all their views.
* ``s_dis = 1 - mean_c max_{k != c} cos(g'_c, g'_k)``, g'_c the mean class token of object c.
* ``g_dis = 1 - mean_c max_{k != c} IoU3D(B_c, B_k)``, boxes centre-aligned (extents only).
* ``alpha = lambda_sem s_dis / (lambda_sem s_dis + g_dis + eps)``;
  ``e_app > tau_app`` -> (1, 0, 0), else ``(alpha (1-e_app), e_app, (1-alpha)(1-e_app))``.

One-object sets: "max over k != c" has no k. We define s_dis = g_dis = 1 for them (a lone object has
nothing to be confused with), which gives alpha = lambda_sem / (lambda_sem + 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

H_BINS = 180  # OpenCV 8-bit hue range [0, 180)
S_BINS = 256  # OpenCV 8-bit saturation range [0, 256)
N_BINS = H_BINS * S_BINS  # N_B = 46,080
LAMBDA_SEM = 3.0  # semantic-priority constant lambda_sem
TAU_APP = 0.25  # texture gate tau_app
EPS = 1e-6  # epsilon in alpha
SINGLE_OBJECT_DIS = 1.0  # s_dis and g_dis of a one-object set (see module docstring)


@dataclass(frozen=True)
class CueWeights:
    """The fixed object-set weights (w_sem, w_app, w_geo); they sum to 1."""

    w_sem: float
    w_app: float
    w_geo: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.w_sem, self.w_app, self.w_geo)


@numba.njit(cache=True, nogil=True)
def _hs_entropy_kernel(hsv: np.ndarray, mask: np.ndarray) -> float:
    """Normalised Shannon entropy of the joint (h, s) histogram of the masked pixels."""
    hist = np.zeros(H_BINS * S_BINS, dtype=np.int64)
    n = 0
    rows, cols = mask.shape
    for i in range(rows):
        for j in range(cols):
            if mask[i, j]:
                h = hsv[i, j, 0]
                if h >= H_BINS:  # cannot happen with OpenCV 8-bit HSV; guard against other sources
                    h = H_BINS - 1
                hist[h * S_BINS + hsv[i, j, 1]] += 1
                n += 1
    if n == 0:
        return 0.0
    ent = 0.0
    inv_n = 1.0 / n
    for b in range(hist.shape[0]):
        c = hist[b]
        if c > 0:
            p = c * inv_n
            ent -= p * math.log2(p)
    return ent / math.log2(H_BINS * S_BINS)


def hs_entropy(rgb: np.ndarray, mask: np.ndarray) -> float:
    """H(I): normalised (h, s) entropy of one template's object pixels, in [0, 1].

    ``rgb`` uint8 [H,W,3] (RGB order), ``mask`` bool-like [H,W]. An empty mask has no object pixels
    and therefore no texture evidence: it returns 0.0 (callers that need a view to be non-empty,
    like :func:`e_app`, check that themselves).
    """
    rgb = np.asarray(rgb)
    mask = np.asarray(mask)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"hs_entropy: rgb must be uint8 [H,W,3], got {rgb.dtype} {rgb.shape}")
    if mask.shape != rgb.shape[:2]:
        raise ValueError(f"hs_entropy: mask shape {mask.shape} != image shape {rgb.shape[:2]}")
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    return float(_hs_entropy_kernel(hsv, np.ascontiguousarray(mask, dtype=np.bool_)))


def view_entropies(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """H(I^v) for every view of one object: ``rgb`` [V,H,W,3] uint8, ``mask`` [V,H,W] -> float64 [V]."""
    rgb = np.asarray(rgb)
    mask = np.asarray(mask)
    if rgb.ndim != 4 or mask.shape != rgb.shape[:3]:
        raise ValueError(f"view_entropies: need rgb [V,H,W,3] and mask [V,H,W], got {rgb.shape} and {mask.shape}")
    return np.array([hs_entropy(rgb[v], mask[v]) for v in range(rgb.shape[0])], dtype=np.float64)


def e_app(per_object_rgb_masks) -> float:
    """Set-level texture score: mean H over all objects and all their views.

    ``per_object_rgb_masks``: iterable of ``(rgb [V,H,W,3], mask [V,H,W])``, one per object.
    Every view must contain object pixels (an empty view means a broken template).
    """
    values: list[float] = []
    for idx, (rgb, mask) in enumerate(per_object_rgb_masks):
        empty = np.flatnonzero(~np.asarray(mask).reshape(len(mask), -1).any(axis=1))
        if empty.size:
            raise ValueError(f"e_app: object #{idx} has views with an empty mask: {empty.tolist()}")
        values.extend(view_entropies(rgb, mask).tolist())
    if not values:
        raise ValueError("e_app: the object set is empty")
    return float(np.mean(values))


def iou3d_centre_aligned(size_a, size_b) -> float:
    """IoU of two axis-aligned 3D boxes that share their centre (only the extents matter)."""
    a = np.asarray(size_a, dtype=np.float64)
    b = np.asarray(size_b, dtype=np.float64)
    if a.shape != (3,) or b.shape != (3,) or np.any(a <= 0) or np.any(b <= 0) or not np.all(np.isfinite(a + b)):
        raise ValueError(f"iou3d_centre_aligned: sizes must be 3 positive finite numbers, got {a} and {b}")
    inter = float(np.prod(np.minimum(a, b)))
    return inter / (float(np.prod(a)) + float(np.prod(b)) - inter)


def _one_minus_mean_nearest(sim: np.ndarray) -> float:
    """1 - mean_c max_{k != c} sim[c, k]."""
    sim = sim.astype(np.float64, copy=True)
    np.fill_diagonal(sim, -np.inf)
    return float(1.0 - np.mean(sim.max(axis=1)))


def g_dis(sizes) -> float:
    """Geometric discriminability from centre-aligned 3D boxes; ``sizes`` [C,3] (any length unit)."""
    sizes = np.asarray(sizes, dtype=np.float64)
    if sizes.ndim != 2 or sizes.shape[1] != 3 or sizes.shape[0] == 0:
        raise ValueError(f"g_dis: sizes must be [C,3] with C >= 1, got {sizes.shape}")
    n = sizes.shape[0]
    if n == 1:
        return SINGLE_OBJECT_DIS
    iou = np.array([[iou3d_centre_aligned(sizes[i], sizes[j]) for j in range(n)] for i in range(n)])
    return _one_minus_mean_nearest(iou)


def s_dis(prototypes) -> float:
    """Semantic discriminability from class-token prototypes g'_c, ``prototypes`` [C,D] (cosine)."""
    g = np.asarray(prototypes, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] == 0:
        raise ValueError(f"s_dis: prototypes must be [C,D] with C >= 1, got {g.shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("s_dis: prototypes contain non-finite values")
    if g.shape[0] == 1:
        return SINGLE_OBJECT_DIS
    norms = np.linalg.norm(g, axis=1, keepdims=True)
    if np.any(norms == 0):
        raise ValueError("s_dis: a prototype has zero norm")
    gn = g / norms
    return _one_minus_mean_nearest(gn @ gn.T)


def semantic_geometry_split(s_dis_value: float, g_dis_value: float, lambda_sem: float = LAMBDA_SEM, eps: float = EPS) -> float:
    """alpha = lambda_sem s_dis / (lambda_sem s_dis + g_dis + eps)."""
    num = lambda_sem * s_dis_value
    return float(num / (num + g_dis_value + eps))


def cue_weights(
    s_dis: float,
    e_app: float,
    g_dis: float,
    lambda_sem: float = LAMBDA_SEM,
    tau_app: float = TAU_APP,
    eps: float = EPS,
) -> CueWeights:
    """(w_sem, w_app, w_geo) from the three object-set statistics (paper Sec. 3.1)."""
    for name, v in (("s_dis", s_dis), ("e_app", e_app), ("g_dis", g_dis)):
        if not math.isfinite(v):
            raise ValueError(f"cue_weights: {name} must be finite, got {v}")
    if not 0.0 <= e_app <= 1.0:
        raise ValueError(f"cue_weights: e_app must be in [0, 1], got {e_app}")
    if e_app > tau_app:
        return CueWeights(1.0, 0.0, 0.0)
    alpha = semantic_geometry_split(s_dis, g_dis, lambda_sem, eps)
    return CueWeights(alpha * (1.0 - e_app), float(e_app), (1.0 - alpha) * (1.0 - e_app))
