"""CLON: cue-calibrated linguistic object onboarding.

Stages (one package each): ``clon.onboarding`` (CAD -> templates, linguistic memory, cue statistics),
``clon.export`` (SAM 3 / DINOv3 -> ONNX, one bundle file), ``clon.artifacts`` (torch-free on-disk formats),
``clon.runtime`` (torch-free detection), ``clon.robot`` (SO-101), ``clon.benchmarks`` (evaluation, latency).
"""

__version__ = "0.1.0"
