"""clon.runtime: torch-free detection (onnxruntime, numpy, numba, OpenCV). Never imports torch/transformers.

    from clon.runtime import Detector, DetectorConfig

The public names load on first use (PEP 562), so importing a submodule (or ``clon --help``) stays light.
"""

_EXPORTS = {
    "Detector": "clon.runtime.detector", "DetectorConfig": "clon.runtime.detector", "ConfigError": "clon.runtime.detector",
    "Detections": "clon.runtime.detections", "Proposals": "clon.runtime.proposals", "PackedMasks": "clon.runtime.masks",
    "InputError": "clon.runtime.inputs", "read_image": "clon.runtime.inputs", "read_depth": "clon.runtime.inputs",
    "read_camera": "clon.runtime.inputs",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'clon.runtime' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_EXPORTS[name]), name)
