"""Micro-benchmarks of the runtime's non-network kernels: mask NMS (numba vs numpy) and HSV entropy.

Both kernels are the runtime's own (``clon.runtime.nms``, ``clon.runtime.cues``); this module only
builds realistic inputs, times them (compilation / warm-up excluded, median + spread over repeats) and
checks that the fast and the reference implementations agree on the inputs it timed.

NMS input: SAM 3 style pools — each object is found by several prompts, so masks come in clusters
of near-duplicates (IoU ~0.8-0.95) plus a few stray regions, spread over a 640 x 480 image.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

NMS_SIZES = (50, 200, 500)
IMAGE_HW = (480, 640)
DUPLICATES_PER_OBJECT = 4  # prompts that find the same object (4 phrases per object in the memory)


@dataclass
class Timing:
    """Wall-clock samples of one measured call, summarised (seconds)."""

    median: float
    min: float
    max: float
    iqr: float
    n: int

    @classmethod
    def of(cls, samples) -> "Timing":
        s = np.asarray(list(samples), dtype=np.float64)
        if s.size == 0:
            return cls(float("nan"), float("nan"), float("nan"), float("nan"), 0)
        q1, q3 = np.percentile(s, [25, 75])
        return cls(float(np.median(s)), float(s.min()), float(s.max()), float(q3 - q1), int(s.size))

    def as_dict(self) -> dict:
        return asdict(self)


def time_call(fn, repeats: int, warmup: int = 1) -> tuple[Timing, object]:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times timed; returns (Timing, last result)."""
    out = None
    for _ in range(max(0, warmup)):
        out = fn()
    samples = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        samples.append(time.perf_counter() - t0)
    return Timing.of(samples), out


def synthetic_masks(n: int, image_hw: tuple[int, int] = IMAGE_HW, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` bool masks [n,H,W] in clusters of jittered ellipses (same object, several prompts) + scores."""
    rng = np.random.default_rng(seed)
    h, w = image_hw
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    masks = np.zeros((n, h, w), dtype=bool)
    n_obj = max(1, n // DUPLICATES_PER_OBJECT)
    centres = np.stack([rng.uniform(0.1 * h, 0.9 * h, n_obj), rng.uniform(0.1 * w, 0.9 * w, n_obj)], axis=1)
    radii = rng.uniform(12, 60, (n_obj, 2))
    for i in range(n):
        k = i % n_obj
        cy, cx = centres[k] + rng.normal(0, 2.0, 2)
        ry, rx = radii[k] * rng.uniform(0.93, 1.07, 2)
        masks[i] = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
    return masks, rng.uniform(0.3, 1.0, n).astype(np.float32)


def bench_nms(sizes=NMS_SIZES, repeats: int = 3, reference_repeats: int = 1, image_hw=IMAGE_HW, tau_iou: float | None = None) -> list[dict]:
    """numba ``mask_nms`` vs numpy ``mask_nms_reference`` on the same pools; also checks they agree."""
    from clon.runtime import nms

    tau = nms.TAU_IOU if tau_iou is None else float(tau_iou)
    nms.mask_nms(*synthetic_masks(4, image_hw, seed=99), tau)  # numba compile / cache load, not timed
    rows = []
    for n in sizes:
        masks, scores = synthetic_masks(int(n), image_hw, seed=int(n))
        t_fast, keep_fast = time_call(lambda: nms.mask_nms(masks, scores, tau), repeats, warmup=1)
        t_ref, keep_ref = time_call(lambda: nms.mask_nms_reference(masks, scores, tau), reference_repeats, warmup=0)
        rows.append({
            "masks": int(n),
            "image_hw": list(image_hw),
            "tau_iou": tau,
            "kept": int(len(keep_fast)),
            "agree": bool(np.array_equal(np.asarray(keep_fast), np.asarray(keep_ref))),
            "numba_s": t_fast.as_dict(),
            "numpy_s": t_ref.as_dict(),
            "speedup": t_ref.median / t_fast.median if t_fast.median > 0 else float("inf"),
        })
    return rows


def hs_entropy_numpy(rgb: np.ndarray, mask: np.ndarray) -> float:
    """Plain numpy H(I) (bincount over the 180 x 256 (h, s) bins): the baseline the numba kernel is timed against."""
    import cv2

    from clon.runtime import cues

    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    m = np.asarray(mask, dtype=bool)
    h = np.minimum(hsv[..., 0][m].astype(np.int64), cues.H_BINS - 1)
    idx = h * cues.S_BINS + hsv[..., 1][m].astype(np.int64)
    if idx.size == 0:
        return 0.0
    p = np.bincount(idx, minlength=cues.N_BINS).astype(np.float64)
    p = p[p > 0] / idx.size
    return float(-(p * np.log2(p)).sum() / np.log2(cues.N_BINS))


def synthetic_template(image_hw=IMAGE_HW, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 640 x 480 CNOS-style template: textured object in the centre, black background, its mask."""
    rng = np.random.default_rng(seed)
    h, w = image_hw
    yy, xx = np.mgrid[0:h, 0:w]
    mask = ((yy - h / 2) / (0.3 * h)) ** 2 + ((xx - w / 2) / (0.25 * w)) ** 2 <= 1.0
    rgb = np.zeros((h, w, 3), dtype=np.uint8)
    rgb[mask] = rng.integers(0, 256, (int(mask.sum()), 3), dtype=np.uint8)
    return rgb, mask


def bench_entropy(repeats: int = 5, views: int = 42, image_hw=IMAGE_HW) -> dict:
    """H(I) of one template and of one object's 42 views (numba kernel vs the numpy baseline)."""
    from clon.runtime import cues

    rgb, mask = synthetic_template(image_hw)
    cues.hs_entropy(rgb, mask)  # compile / cache load
    t_fast, h_fast = time_call(lambda: cues.hs_entropy(rgb, mask), repeats, warmup=1)
    t_np, h_np = time_call(lambda: hs_entropy_numpy(rgb, mask), repeats, warmup=1)
    return {
        "image_hw": list(image_hw),
        "object_pixels": int(mask.sum()),
        "numba_per_view_s": t_fast.as_dict(),
        "numpy_per_view_s": t_np.as_dict(),
        "numba_per_object_s": t_fast.median * views,
        "views_per_object": views,
        "speedup": t_np.median / t_fast.median if t_fast.median > 0 else float("inf"),
        "agree": bool(abs(float(h_fast) - float(h_np)) < 1e-9),
        "value": float(h_fast),
    }


def run_micro(nms_sizes=NMS_SIZES, repeats: int = 3, quick: bool = False) -> dict:
    """Both micro-benchmarks; ``quick`` shrinks the image (CI smoke test), not the mask counts' meaning."""
    hw = (120, 160) if quick else IMAGE_HW
    return {
        "nms": bench_nms(nms_sizes, repeats=repeats, image_hw=hw),
        "hs_entropy": bench_entropy(repeats=repeats, image_hw=hw),
    }


def micro_markdown(micro: dict) -> str:
    """Markdown tables for the micro-benchmarks."""
    lines = ["| masks | kept | numba NMS (ms) | numpy NMS (ms) | speed-up | same keep list |", "|---:|---:|---:|---:|---:|:--:|"]
    for r in micro.get("nms", []):
        lines.append(
            f"| {r['masks']} | {r['kept']} | {1e3 * r['numba_s']['median']:.2f} | {1e3 * r['numpy_s']['median']:.1f} | "
            f"{r['speedup']:.1f}x | {'yes' if r['agree'] else 'NO'} |"
        )
    e = micro.get("hs_entropy")
    if e:
        lines += [
            "",
            f"HSV entropy H(I), {e['image_hw'][1]}x{e['image_hw'][0]} template, {e['object_pixels']} object pixels: "
            f"numba {1e3 * e['numba_per_view_s']['median']:.2f} ms/view ({1e3 * e['numba_per_object_s']:.0f} ms per object of "
            f"{e['views_per_object']} views), numpy {1e3 * e['numpy_per_view_s']['median']:.2f} ms/view "
            f"({e['speedup']:.1f}x), values agree: {'yes' if e['agree'] else 'NO'}.",
        ]
    return "\n".join(lines)
