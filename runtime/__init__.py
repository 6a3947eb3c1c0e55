"""clon.runtime: torch-free detection (onnxruntime, numpy, numba, OpenCV). Never imports torch/transformers."""
