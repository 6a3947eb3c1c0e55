"""clon.benchmarks.latency: ``clon bench`` (latency and memory per image, clon runtime vs PyTorch) and ``clon micro``.

Modules, one job each: ``constants`` (sizes, stages, the paper's rows, targets), ``options`` (``BenchOptions``
and its CLI parsing), ``machine`` (RSS probes, machine and versions), ``synthetic`` (the benchmark scene,
object set and bundle), ``variants`` (the runtime pieces of each execution variant), ``threshold`` and ``memory_probe``,
``worker`` (one variant in its own process), ``prepare`` (random-weight bundles), ``harness`` (one subprocess
per variant), ``analysis`` and ``report`` (ratios, targets; JSON, markdown, PNG), ``cli``; ``micro``,
``reference_torch``, ``export_bench`` and ``server_load`` beside them.

The public names load on first use (PEP 562), so ``clon bench --help`` imports no numpy.
"""

_EXPORTS = {
    "BenchError": "constants", "prompts_for": "constants", "SCHEMA": "constants", "RANDOM_NOTE": "constants",
    "DEFAULT_SIZES": "constants", "PHRASES_PER_OBJECT": "constants",
    "N_VIEWS": "constants", "PAPER_ROWS": "constants", "STAGES": "constants", "NETWORK_STAGES": "constants",
    "PATH_KINDS": "constants", "KEPT_PER_PROMPT": "constants", "IMAGE_HW": "constants",
    "TARGET_REF_RATIO_122": "constants", "TARGET_REF_RATIO_10": "constants", "TARGET_FLOOR_RATIO": "constants",
    "TARGET_NON_NETWORK": "constants", "TARGET_DECODER_GB_PER_PROMPT": "constants", "TARGET_PEAK_RSS_GB": "constants",
    "TARGET_NMS_SPEEDUP": "constants",
    "BenchOptions": "options", "parse_sizes": "options", "parse_list": "options", "options_from_args": "options",
    "summarise": "stats", "network_seconds": "stats", "non_network_share": "stats", "linear_fit": "stats",
    "calibrated_threshold": "threshold", "calibrate": "threshold",
    "rss_gb": "machine", "peak_rss_gb": "machine", "gpu_memory_gb": "machine", "reset_peak_rss": "machine",
    "machine_info": "machine", "versions": "machine",
    "synthetic_scene": "synthetic", "synthetic_memory": "synthetic", "synthetic_prompts": "synthetic",
    "write_bench_bundle": "synthetic", "subset_bundle": "synthetic",
    "session_options": "variants", "build_path": "variants", "floor_pass": "variants",
    "decoder_memory_probe": "memory_probe",
    "run_worker": "worker", "run_floor": "worker", "REFERENCE_SCALED_STAGES": "worker",
    "prepare_random": "prepare",
    "run_bench": "harness",
    "med": "analysis", "projection": "analysis", "ratios": "analysis", "targets": "analysis", "floor_of_best": "analysis",
    "NOT_MEANINGFUL_TINY": "analysis", "size_bound_targets": "analysis",
    "TINY_SIZES": "constants", "TINY_PATHS": "constants", "TINY_PRECISIONS": "constants", "default_plan": "options",
    "build_report": "report", "report_markdown": "report", "plot_report": "report", "write_outputs": "report",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'clon.benchmarks.latency' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
