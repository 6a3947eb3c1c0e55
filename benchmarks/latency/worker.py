"""The worker: one path over all object-set sizes, in its own process (``python -m clon.benchmarks.latency worker``)."""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from clon.artifacts.bundle import read_bundle
from clon.benchmarks.latency.threshold import calibrate
from clon.benchmarks.latency.constants import IMAGE_HW, KEPT_PER_PROMPT, STAGES, prompts_for
from clon.benchmarks.latency.machine import gpu_memory_gb, peak_rss_gb, reset_peak_rss, rss_gb
from clon.benchmarks.latency.memory_probe import decoder_memory_probe
from clon.benchmarks.latency.variants import session_options, build_path, floor_pass
from clon.benchmarks.latency.progress import progress
from clon.benchmarks.latency.proposal_count import FixedProposalDetector, describe_fill, lower_threshold_until_filled, target_for
from clon.benchmarks.latency.stats import non_network_share, summarise
from clon.benchmarks.latency.synthetic import subset_bundle, synthetic_scene
from clon.runtime.descriptors import DescriptorExtractor
from clon.runtime.detector import DetectorConfig
from clon.runtime.proposals import Sam3Proposer


def _stage_dict(timings: dict) -> dict:
    out = {k: float(timings.get(k, 0.0) or 0.0) for k in STAGES}
    if "proposals" in timings and not any(out[k] for k in ("image_encoder", "prompt_decoding")):
        out["prompt_decoding"] = float(timings["proposals"])
    return out


REFERENCE_SCALED_STAGES = ("image_encoder", "text_encoder", "prompt_decoding", "mask_upsampling")


def _scaled_total(stages: dict, extra: dict) -> dict:
    """With ``--reference-prompts N`` the reference proposer reports its per-prompt stages already
    scaled by P/N, but the detector's measured total covers only the N prompts run: add the
    unmeasured (P - N) prompts' share so the total matches its stages."""
    scale = float(extra.get("time_scale", 1.0) or 1.0)
    if scale != 1.0:
        scaled = sum(stages.get(k, 0.0) for k in REFERENCE_SCALED_STAGES)
        stages["total"] += scaled * (1.0 - 1.0 / scale)
    return stages


def _image_measure(run, repeats: int, warmup: int, reset_ok: bool, gpu: bool = False):
    """Warm-up (untimed) then ``repeats`` timed images; per image stage timings, counts, peak RSS (and
    GPU memory: torch's peak allocation, or what nvidia-smi shows this process holding for onnxruntime).
    The warm-up images' peak RSS is kept too (``warmup_peak_rss_gb`` on each sample): a fresh process's
    first image can peak above the steady state, and that is what a robot restarting its detector sees."""
    warmup_peak = None
    if warmup > 0:
        if reset_ok:
            reset_peak_rss()
        for _ in range(warmup):
            run()
        warmup_peak = peak_rss_gb()
    samples = []
    for _ in range(max(1, repeats)):
        if reset_ok:
            reset_peak_rss()
        torch_gpu = gpu and "torch" in sys.modules and sys.modules["torch"].cuda.is_available()
        if torch_gpu:
            sys.modules["torch"].cuda.reset_peak_memory_stats()
        before = rss_gb()
        stages, counts, extra = run()
        sample = {"stages": stages, "counts": counts, "extra": extra, "rss_before_gb": before, "peak_rss_gb": peak_rss_gb(),
                  "warmup_peak_rss_gb": warmup_peak}
        if gpu:
            smi = gpu_memory_gb()
            tg = sys.modules["torch"].cuda.max_memory_allocated() / 1024**3 if torch_gpu else None
            sample["gpu_memory_gb"] = max(v for v in (smi, tg, 0.0) if v is not None)
        samples.append(sample)
    return samples


def _aggregate(samples: list[dict]) -> dict:
    stages = {k: summarise([s["stages"].get(k, 0.0) for s in samples]) for k in STAGES}
    med = {k: v["median"] for k, v in stages.items()}
    share = non_network_share(med)
    return {
        "stages": stages,
        "counts": samples[-1]["counts"],
        "extra": samples[-1]["extra"],
        "peak_rss_gb": max((s["peak_rss_gb"] or 0.0) for s in samples),
        "rss_before_gb": min((s["rss_before_gb"] or 0.0) for s in samples),
        "warmup_peak_rss_gb": samples[0].get("warmup_peak_rss_gb"),
        "non_network_share": share,
        "gpu_memory_gb": max((s.get("gpu_memory_gb") or 0.0) for s in samples) if any("gpu_memory_gb" in s for s in samples) else None,
    }


def run_worker(spec: dict) -> dict:
    """Run one path over all sizes; returns its rows (called in a fresh process by :func:`run_bench`)."""
    t_load = time.perf_counter()
    rss_start = rss_gb()
    bundle = read_bundle(spec["bundle"], cache_dir=spec.get("cache_dir"))
    rgb, depth, K = synthetic_scene(tuple(spec.get("image_hw", IMAGE_HW)), int(spec.get("image_seed", 0)))
    reset_ok = reset_peak_rss()
    if spec["path"] == "floor":
        rows = run_floor(spec, bundle, rgb, reset_ok)
        return {"spec": spec, "rows": rows, "load_s": time.perf_counter() - t_load, "rss_start_gb": rss_start,
                "decoder_memory": decoder_memory_probe(bundle, rgb, spec) if reset_ok else None, "peak_method": "VmHWM reset per image" if reset_ok else "ru_maxrss (process peak)"}

    engine = None
    if spec.get("engine") == "auto":  # --engine auto: gated and timed here, first use of the bundle on this machine
        t_gate = time.perf_counter()
        from clon.runtime.engine_choice import choose

        engine = choose(bundle, "auto", "auto", spec.get("threads"), log=progress)
        engine["gate_s"] = time.perf_counter() - t_gate
        spec = {**spec, "engine": engine["engine"], "compute": engine["compute"], "fp32_graphs": engine["fp32_graphs"]}
        progress(f"{spec['name']}: --engine auto chose {engine['name']} (gate: {engine['gate']}) in {engine['gate_s']:.1f} s")
    proposer, descriptor, keep_alive = build_path(spec, bundle)
    load_s = time.perf_counter() - t_load - (engine or {}).get("gate_s", 0.0)
    rss_models = rss_gb()
    calibration = None
    if spec.get("score_threshold") is None:
        calibration = calibrate(proposer, rgb, prompts_for(1), float(spec.get("kept_per_prompt", KEPT_PER_PROMPT)),
                                int(spec.get("chunk_size") or 2))
        spec = {**spec, "score_threshold": calibration["threshold"]}
        progress(f"calibrated SAM 3 score threshold {calibration['threshold']:.4f} (random weights; "
                  f"{calibration['above_0.5']} queries above 0.5) in {calibration['seconds']:.1f} s")
        if spec.get("calibrate_only"):
            return {"spec": spec, "rows": [], "calibration": calibration}
    defaults = DetectorConfig()
    config = DetectorConfig(score_threshold=float(spec["score_threshold"]), chunk_size=int(spec.get("chunk_size") or defaults.chunk_size),
                            descriptor_batch=int(spec.get("descriptor_batch") or defaults.descriptor_batch))
    rows = []
    for n_obj in spec["sizes"]:
        det = FixedProposalDetector(subset_bundle(bundle, n_obj), descriptor, dataclasses.replace(config), proposer=proposer)
        det.target, source = target_for(spec.get("proposals"), n_obj)
        how = lower_threshold_until_filled(det, rgb, float(spec.get("kept_per_prompt", KEPT_PER_PROMPT)), progress) if det.target else {}
        n_prompts = len(det.prompt_ids)

        def run():
            dets = det(rgb, depth_mm=depth, K=K)
            extra = dict(getattr(proposer, "last_info", {}) or {})
            return _scaled_total(_stage_dict(dets.timings), extra), dict(dets.counts), extra

        samples = _image_measure(run, int(spec["repeats"]), int(spec["warmup"]) if not rows else int(spec.get("warmup_later", spec["warmup"])), reset_ok,
                                 spec.get("device") == "cuda")
        row = {"objects": n_obj, "prompts": n_prompts, "path": spec["name"], **_aggregate(samples),
               "proposals": proposal_record(det, source, how)}
        rows.append(row)
        progress(f"{spec['name']}: {n_obj} objects / {n_prompts} prompts: {row['stages']['total']['median']:.2f} s per image, "
                  f"peak RSS {row['peak_rss_gb']:.2f} GB; {row['proposals']['line']}")
        del det
    del keep_alive
    return {"spec": spec, "rows": rows, "load_s": load_s, "rss_start_gb": rss_start, "rss_models_gb": rss_models,
            "calibration": calibration, "engine": engine,
            "peak_method": "VmHWM reset per image" if reset_ok else "ru_maxrss (process peak)"}


def proposal_record(det, source: str, how: dict) -> dict:
    """What a row states about its proposal count (``--proposals``)."""
    if det.target is None:
        return {"mode": "real", "target": None, "source": source, "line": source}
    fill = det.last_fill or {}
    return {"mode": "fixed", "target": det.target, "source": source, **fill, **how, "line": describe_fill(fill, how, source)}


def run_floor(spec: dict, bundle, rgb: np.ndarray, reset_ok: bool) -> list[dict]:
    """The floor: only the unavoidable network calls, timed one by one with onnxruntime.

    one vision pass + P decoder passes of ONE prompt each + one mask-head call on the kept queries +
    one DINOv3 batch of N crops (N = the clon path's proposals after NMS at that size).
    """
    options = session_options(spec)
    proposer = Sam3Proposer.from_bundle(bundle, options)
    descriptor = DescriptorExtractor.from_bundle(bundle, options)
    crops_for = {int(k): int(v) for k, v in (spec.get("crops") or {}).items()}
    rows = []
    for n_obj in spec["sizes"]:
        n_prompts = len(subset_bundle(bundle, n_obj).manifest.prompts)
        n_crops = crops_for.get(n_obj, 0)
        crops = np.random.default_rng(n_obj).normal(size=(n_crops, 3, descriptor.prep.size, descriptor.prep.size)).astype(np.float32)

        def run():
            stages = floor_pass(proposer, descriptor, rgb, n_prompts, float(spec["score_threshold"]), crops)
            return stages, {"prompts": n_prompts, "crops": n_crops}, {}

        samples = _image_measure(run, int(spec["repeats"]), int(spec["warmup"]) if not rows else int(spec.get("warmup_later", spec["warmup"])), reset_ok,
                                 spec.get("device") == "cuda")
        row = {"objects": n_obj, "prompts": n_prompts, "path": "floor", **_aggregate(samples)}
        rows.append(row)
        progress(f"floor: {n_obj} objects / {n_prompts} prompts: {row['stages']['total']['median']:.2f} s")
    return rows
