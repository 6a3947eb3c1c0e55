"""DINOv3 descriptors of proposals and templates: CNOS crop preprocessing + the ``dinov3`` ORT graph.

Crop (CNOS, the same for scene proposals and rendered templates so they are comparable):

1. mask out the background: pixels outside the mask become black (the templates are rendered on
   black, so both sides see the object on the same background);
2. crop to the box (float xyxy -> integer pixels, floor/ceil, clipped to the image);
3. ``/255`` then scale the longest side to 224 with a bilinear *antialiased* resize — the
   operation of transformers' ``DINOv3ViTImageProcessor`` (rescale -> resize(antialias=True) ->
   normalise); ``cv2.INTER_LINEAR`` does not antialias when shrinking and is off by up to 0.5;
4. pad to 224 x 224 with black, centred (CNOS: top = (224 - h) // 2, left likewise);
5. ImageNet mean/std.

Patch validity (SAM-6D): the mask goes through the same crop/resize/pad; a 16 x 16 patch is valid
when its mean mask coverage is > 0.5.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numba
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CROP_SIZE = 224
PATCH = 16
PATCH_VALID_COVERAGE = 0.5  # SAM-6D: a patch counts when more than half of it is object
DEFAULT_BATCH = 16  # crops per ORT call: bounds memory for ViT-L (~1 GB activations at 16)


# ----------------------------------------------------------------------------------------------------
# Antialiased bilinear resize (PIL / torch ``antialias=True`` algorithm), numpy only
# ----------------------------------------------------------------------------------------------------


def _aa_weights(in_size: int, out_size: int) -> np.ndarray:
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
    w = _aa_weights(in_size, out_size)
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


# ----------------------------------------------------------------------------------------------------
# CNOS crop
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CropPrep:
    """Preprocessing constants of the DINOv3 graph (from the bundle manifest / graph metadata)."""

    size: int = CROP_SIZE
    patch: int = PATCH
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    @property
    def grid(self) -> int:
        return self.size // self.patch

    @classmethod
    def from_session(cls, session) -> "CropPrep":
        """Constants from the graph's ONNX metadata (``clon.preprocessing``), defaults where absent."""
        import json

        try:
            raw = session.get_modelmeta().custom_metadata_map.get("clon.preprocessing")
            p = json.loads(raw) if raw else {}
        except Exception:
            p = {}
        return cls.from_dict(p if isinstance(p, dict) else {})

    @classmethod
    def from_manifest(cls, manifest: dict) -> "CropPrep":
        return cls.from_dict(manifest.get("preprocessing", {}).get("dinov3", {}))

    @classmethod
    def from_dict(cls, p: dict) -> "CropPrep":
        return cls(
            size=int(p.get("size", CROP_SIZE)),
            patch=int(p.get("patch", PATCH)),
            mean=tuple(float(v) for v in p.get("mean", IMAGENET_MEAN)),
            std=tuple(float(v) for v in p.get("std", IMAGENET_STD)),
        )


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


def scaled_size(h: int, w: int, size: int = CROP_SIZE) -> tuple[int, int]:
    """(h', w') with the longest side = size and the aspect ratio kept (each side >= 1)."""
    s = size / max(h, w)
    return (size if h >= w else max(1, int(round(h * s)))), (size if w >= h else max(1, int(round(w * s))))


def cnos_crop(rgb: np.ndarray, mask: np.ndarray, box_xyxy, prep: CropPrep = CropPrep()) -> tuple[np.ndarray, np.ndarray]:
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


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight xyxy boxes (x1/y1 exclusive) [N,4] float32 of bool masks; empty masks give a 1-px box at 0."""
    masks = np.asarray(masks, dtype=bool)
    out = np.zeros((len(masks), 4), dtype=np.float32)
    out[:, 2:] = 1
    for i, m in enumerate(masks):
        r = np.flatnonzero(m.any(axis=1))
        if r.size:
            c = np.flatnonzero(m.any(axis=0))
            out[i] = (c[0], r[0], c[-1] + 1, r[-1] + 1)
    return out


def prepare_crops(rgb: np.ndarray, masks: np.ndarray, boxes_xyxy: np.ndarray, prep: CropPrep = CropPrep()) -> tuple[np.ndarray, np.ndarray]:
    """All proposals -> (pixel_values [N,3,S,S], patch_valid [N,Np])."""
    n = len(masks)
    pv = np.zeros((n, 3, prep.size, prep.size), dtype=np.float32)
    valid = np.zeros((n, prep.grid * prep.grid), dtype=bool)
    for i in range(n):
        pv[i], valid[i] = cnos_crop(rgb, masks[i], boxes_xyxy[i], prep)
    return pv, valid


# ----------------------------------------------------------------------------------------------------
# The DINOv3 graph
# ----------------------------------------------------------------------------------------------------


class DescriptorExtractor:
    """CNOS crops -> DINOv3 class token + patch tokens through the bundle's ``dinov3`` ORT graph."""

    def __init__(self, session, prep: CropPrep | None = None, batch_size: int = DEFAULT_BATCH):
        self.session = session
        self.prep = prep if prep is not None else CropPrep.from_session(session)
        if self.prep.size % self.prep.patch:
            from clon.errors import ClonError

            raise ClonError(f"dinov3 preprocessing: crop size {self.prep.size} is not a multiple of patch {self.prep.patch}")
        self.batch_size = max(1, int(batch_size))
        inputs = [i.name for i in session.get_inputs()]
        outputs = [o.name for o in session.get_outputs()]
        self.input_name = "pixel_values" if "pixel_values" in inputs else inputs[0]
        for need in ("cls_token", "patch_tokens"):
            if need not in outputs:
                from clon.errors import ClonError

                raise ClonError(f"dinov3 graph: expected output {need!r}, graph has {outputs}")
        self.last_timings: dict[str, float] = {}

    @classmethod
    def from_bundle(cls, bundle, session_options=None, batch_size: int = DEFAULT_BATCH) -> "DescriptorExtractor":
        from clon.runtime.sessions import make_session

        session = make_session(bundle.graph_path("dinov3"), session_options)
        prep = CropPrep.from_manifest(bundle.manifest) if bundle.manifest.get("preprocessing", {}).get("dinov3") else None
        return cls(session, prep, batch_size)

    def run(self, pixel_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pixel_values [N,3,S,S] -> (cls [N,D], patches [N,Np,D]) in batches of ``batch_size``."""
        cls_out, patch_out = [], []
        for s in range(0, len(pixel_values), self.batch_size):
            c, p = self.session.run(["cls_token", "patch_tokens"], {self.input_name: pixel_values[s : s + self.batch_size]})
            cls_out.append(c)
            patch_out.append(p)
        if not cls_out:
            d = self.session.get_outputs()[0].shape[-1]
            d = d if isinstance(d, int) else 0
            return np.zeros((0, d), np.float32), np.zeros((0, self.prep.grid**2, d), np.float32)
        patches = np.concatenate(patch_out)
        if patches.shape[1] != self.prep.grid**2:
            from clon.errors import ClonError

            raise ClonError(f"dinov3 graph: patch_tokens has {patches.shape[1]} patches, expected {self.prep.grid**2} for {self.prep.size}/{self.prep.patch}")
        return np.concatenate(cls_out).astype(np.float32), patches.astype(np.float32)

    def describe(self, rgb: np.ndarray, masks: np.ndarray, boxes_xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Proposals of one image -> (cls [N,D], patches [N,Np,D], patch_valid [N,Np]).

        ``last_timings`` gets 'crops' and 'descriptor' seconds."""
        t0 = time.perf_counter()
        pv, valid = prepare_crops(rgb, masks, boxes_xyxy, self.prep)
        t1 = time.perf_counter()
        cls_tok, patches = self.run(pv)
        self.last_timings = {"crops": t1 - t0, "descriptor": time.perf_counter() - t1}
        return cls_tok, patches, valid

    def describe_templates(self, templates) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The V rendered views of one object (``Templates``: rgb [V,H,W,3], mask [V,H,W]) -> same as
        ``describe``; each view is cropped to its mask's tight box."""
        masks = np.asarray(templates.mask, dtype=bool)
        rgbs = np.asarray(templates.rgb)
        out_pv = np.zeros((len(masks), 3, self.prep.size, self.prep.size), dtype=np.float32)
        out_valid = np.zeros((len(masks), self.prep.grid**2), dtype=bool)
        boxes = mask_boxes(masks)
        for v in range(len(masks)):
            out_pv[v], out_valid[v] = cnos_crop(rgbs[v], masks[v], boxes[v], self.prep)
        cls_tok, patches = self.run(out_pv)
        return cls_tok, patches, out_valid
