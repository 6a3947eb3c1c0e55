"""clon.export: SAM 3 / DINOv3 -> ONNX, precomputed embeddings and descriptors -> one bundle (offline, torch)."""
