"""Peak resident memory of the clon runtime stage by stage, on one image (a script, not a test).

    python -m clon.benchmarks.latency.stage_memory --bundle full.clon --image noise --threshold 0.4336 --out mem.json

A thread samples VmRSS every 10 ms (and each stage at its start and end) and charges each sample to the
stage running then (SAM 3 vision, decoder, mask head, mask upsampling, NMS, descriptor; "other" for the
rest of ``Detector.detect``). The
stages are found by wrapping the runtime's own methods for the duration of the run. ``--image noise``
(uniform noise) is the worst case for memory: on a random-weight bundle far more queries pass a
calibrated threshold there than on a scene (34 prompts: 6,751 kept queries against 1,427).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from clon import cli_args

STAGES = (  # (label, module, owner attribute or None for a module function, name)
    ("vision", "clon.runtime.proposals", "Sam3Proposer", "encode_image"),
    ("decoder", "clon.runtime.proposals", "Sam3Proposer", "decode"),
    ("mask", "clon.runtime.proposals", "Sam3Proposer", "mask_logits"),
    ("upsample", "clon.runtime.proposals", None, "upsample_masks"),
    ("nms", "clon.runtime.detector", None, "mask_nms"),
    ("descriptor", "clon.runtime.descriptors", "DescriptorExtractor", "describe"),
)


def rss_gb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1e6
    return 0.0


class StageSampler:
    """Peak RSS per stage label; ``label`` is whatever stage is running."""

    def __init__(self, interval: float = 0.01):
        self.label, self.peaks, self.interval = "other", {}, interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def sample(self, label: str) -> None:
        self.peaks[label] = max(self.peaks.get(label, 0.0), rss_gb())

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample(self.label)
            time.sleep(self.interval)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


@contextmanager
def staged(sampler: StageSampler):
    """Wrap the runtime methods of :data:`STAGES` so that ``sampler.label`` follows them."""
    import importlib

    saved = []
    for label, module, owner, name in STAGES:
        target = getattr(importlib.import_module(module), owner) if owner else importlib.import_module(module)
        fn = getattr(target, name)

        def wrapper(*a, _fn=fn, _label=label, **k):
            prev, sampler.label = sampler.label, _label
            sampler.sample(_label)  # a stage shorter than the sampling interval is still seen at its ends
            try:
                return _fn(*a, **k)
            finally:
                sampler.sample(_label)
                sampler.label = prev

        saved.append((target, name, fn))
        setattr(target, name, wrapper)
    try:
        yield
    finally:
        for target, name, fn in saved:
            setattr(target, name, fn)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", required=True, type=Path)
    ap.add_argument("--image", choices=("noise", "scene"), default="noise",
                    help="uniform noise (worst case) or the benchmark's synthetic RGB-D scene")
    ap.add_argument("--threshold", type=float, default=None, help="SAM 3 score threshold (default: the detector's)")
    ap.add_argument("--images", type=cli_args.positive_int(10_000), default=1, help="images in a row (default 1: the first image's peak)")
    ap.add_argument("--out", type=Path, help="write the result as JSON here")
    args = ap.parse_args(argv)
    if args.images < 1:
        ap.error(f"--images must be >= 1, got {args.images}")
    import numpy as np

    from clon.benchmarks.latency.synthetic import synthetic_scene
    from clon.runtime.detector import Detector, DetectorConfig

    from clon.errors import ClonError

    rss_start = rss_gb()
    try:
        config = DetectorConfig() if args.threshold is None else DetectorConfig(score_threshold=args.threshold)
        det = Detector.from_bundle(args.bundle, config)
    except ClonError as exc:  # bad threshold, unreadable or hostile bundle: one line, no traceback
        print(f"stage_memory: {exc}", file=sys.stderr)
        return 2
    rss_loaded = rss_gb()
    rgb, depth, K = synthetic_scene()
    if args.image == "noise":
        rgb, depth = np.random.default_rng(0).integers(0, 256, rgb.shape, dtype=np.uint8), None
    images = []
    with StageSampler() as sampler, staged(sampler):
        for _ in range(args.images):
            sampler.peaks.clear()
            t = time.perf_counter()
            dets = det(rgb, depth_mm=depth, K=K if depth is not None else None)
            images.append({"seconds": round(time.perf_counter() - t, 2), "counts": dict(dets.counts),
                           "kept_queries": (det.proposer.last_info or {}).get("kept_queries"),
                           "peak_gb": {k: round(v, 3) for k, v in sampler.peaks.items()}})
    result = {"bundle": str(args.bundle), "image": args.image, "threshold": det.score_threshold,
              "random_weights": det.random_weights, "rss_start_gb": round(rss_start, 3),
              "rss_loaded_gb": round(rss_loaded, 3), "images": images}
    print(f"loaded: {rss_loaded:.2f} GB" + (" (RANDOM WEIGHTS: detections mean nothing)" if det.random_weights else ""))
    for i, im in enumerate(images):
        peaks = ", ".join(f"{k} {v:.2f}" for k, v in sorted(im["peak_gb"].items(), key=lambda kv: -kv[1]))
        print(f"image {i}: {im['seconds']:.1f} s, {im['kept_queries']} kept queries; peak RSS GB by stage: {peaks}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
