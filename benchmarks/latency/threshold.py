"""SAM 3 score threshold for random weights on the benchmark image (the rule: ``clon.runtime.threshold_calibration``)."""

from __future__ import annotations

import time

import numpy as np

from clon.runtime.config import SAM3_SCORE_THRESHOLD
from clon.runtime.threshold_calibration import calibrated_threshold


def calibrate(proposer, rgb: np.ndarray, n_prompts: int, kept_per_prompt: float, chunk_size: int) -> dict:
    """Score threshold for random weights: keep ~``kept_per_prompt`` queries per prompt on the first
    ``n_prompts`` prompts of the benchmark image (the generic ones and the first object's)."""
    t0 = time.perf_counter()
    ids = np.arange(min(n_prompts, proposer.num_prompts), dtype=np.int64)
    scores = proposer.score_matrix(rgb, ids, chunk_size)
    thr = calibrated_threshold(scores, kept_per_prompt)
    return {"threshold": thr, "kept_per_prompt": float(kept_per_prompt), "prompts": int(len(ids)),
            "score_quantiles": {q: float(np.quantile(scores, q)) for q in (0.5, 0.9, 0.99, 1.0)},
            "above_0.5": int((scores > SAM3_SCORE_THRESHOLD).sum()), "seconds": time.perf_counter() - t0}
