"""Decoder memory per prompt, measured on one decoder call with the CPU memory arena off."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort

from clon.benchmarks.latency.machine import peak_rss_gb, reset_peak_rss, rss_gb
from clon.benchmarks.latency.variants import session_options
from clon.runtime.preprocess import preprocess
from clon.runtime.proposals import Sam3Proposer
from clon.runtime.sessions import resolve_providers


def decoder_memory_probe(bundle, rgb: np.ndarray, spec: dict) -> dict:
    """Peak memory of one decoder call with 1 and with 2 prompts, on a session without the CPU memory
    arena (so each call's activations are returned and measured on their own); per prompt = the difference."""
    options = session_options(spec)
    if options.providers and options.providers[0] != "cpu":
        return {"skipped": "CPU-only probe"}
    so = ort.SessionOptions()
    so.enable_cpu_mem_arena = False
    if options.threads:
        so.intra_op_num_threads = options.threads
    so.log_severity_level = 3
    providers = resolve_providers(options.providers)
    sess = {g: ort.InferenceSession(str(bundle.graph_path(g)), sess_options=so, providers=providers)
            for g in ("sam3_vision", "sam3_decoder", "sam3_mask")}
    proposer = Sam3Proposer(sess["sam3_vision"], sess["sam3_decoder"], sess["sam3_mask"], bundle.arrays["prompt_features"],
                            bundle.arrays["prompt_mask"])

    feats = proposer.encode_image(preprocess(rgb, bundle.manifest.sam3))
    del sess["sam3_vision"]
    out = {}
    for p in (1, 2, 1, 2):  # twice each: the first calls also pay one-time allocations
        reset_peak_rss()
        before = rss_gb()
        proposer.decode(feats, np.arange(p, dtype=np.int64) % proposer.num_prompts)
        out[p] = peak_rss_gb() - before
    return {"delta_gb_1_prompt": out[1], "delta_gb_2_prompts": out[2], "gb_per_prompt": max(0.0, out[2] - out[1]),
            "method": "VmHWM - VmRSS around one decoder call, CPU arena off"}
