"""SAM 3 score threshold for random-weight bundles: keep about K queries per prompt.

Random SAM 3 weights give query scores sigmoid(logit) * sigmoid(presence) that never pass the reference
0.5, so nothing after the decoder would run. Calibrating the threshold on the first image to keep ~K
queries per prompt (the rule of ``clon bench``, benchmarks/latency/threshold.py) makes mask decoding,
NMS, crops, descriptors and scoring run; the detections still mean nothing and every output says so.
"""

from __future__ import annotations

import numpy as np

from clon.runtime.config import SAM3_SCORE_THRESHOLD, ConfigError


def calibrated_threshold(scores: np.ndarray, kept_per_prompt: float) -> float:
    """Score threshold keeping ~``kept_per_prompt`` queries per prompt of ``scores`` [P, Q]: strictly
    between the k-th and (k+1)-th largest score overall, k = round(K / Q * P * Q)."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2 or scores.size == 0:
        raise ConfigError(f"threshold calibration: need scores [P,Q], got shape {scores.shape}")
    q = scores.shape[1]
    frac = min(max(float(kept_per_prompt) / q, 0.0), 1.0)
    flat = np.sort(scores.ravel())[::-1]
    k = int(round(frac * flat.size))
    if k <= 0:
        return float(min(1.0, flat[0] + 1e-6))
    if k >= flat.size:
        return 0.0
    return float(0.5 * (flat[k - 1] + flat[k]))


def calibration_record(scores: np.ndarray, kept_per_prompt: float) -> dict:
    """What a calibrated run states (stderr, ``Detections.calibration``, the ``clon detect`` sidecar)."""
    scores = np.asarray(scores, dtype=np.float64)
    thr = calibrated_threshold(scores, kept_per_prompt)
    return {"kept_per_prompt": float(kept_per_prompt), "threshold": thr, "prompts": int(scores.shape[0]),
            "queries_per_prompt": int(scores.shape[1]), "kept_on_first_image": int((scores > thr).sum()),
            "above_0.5": int((scores > SAM3_SCORE_THRESHOLD).sum())}


def describe(cal: dict) -> str:
    """One line for stderr / overlay banners."""
    return (f"calibrated SAM 3 score threshold {cal['threshold']:.4g} on the first image: keeps ~{cal['kept_per_prompt']:g} "
            f"queries per prompt ({cal['kept_on_first_image']} of {cal['prompts']}x{cal['queries_per_prompt']}; "
            f"{cal['above_0.5']} pass the reference {SAM3_SCORE_THRESHOLD:g})")
