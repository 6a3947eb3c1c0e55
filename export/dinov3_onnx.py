"""The descriptor graph -> ONNX: ImageNet-normalised S px CNOS crops -> (cls_token, patch_tokens).

Any backbone of the seam (``export/descriptor_backbones.py``): DINOv3 ViT (class token + patch tokens, registers
dropped) or MobileNetV2 (global average pool + final feature map). The graph keeps the ``dinov3`` slot
name and signature of the bundle contract; the manifest's ``descriptor`` block says which backbone it is.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from clon.artifacts.manifest import GRAPH_SIGNATURES

from .descriptor_backbones import as_descriptor
from .models import DINOV3_SIZE
from .sam3_onnx import _metadata, export_graph

DINOV3_INPUTS, DINOV3_OUTPUTS = GRAPH_SIGNATURES["dinov3"]


def Dinov3Graph(dinov3):  # noqa: N802 - kept as the constructor name callers use
    """The torch module of the descriptor graph for a DINOv3 model (see ``descriptors.dinov3_descriptor``)."""
    return as_descriptor(dinov3).graph


def dinov3_preprocessing(descriptor) -> dict:
    """The manifest's ``preprocessing.dinov3`` block of any descriptor backbone."""
    return dict(as_descriptor(descriptor).prep)


def example_crops(batch: int = 2, seed: int = 0, size: int = DINOV3_SIZE) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, size, size, generator=gen)


def export_dinov3(descriptor, out_dir: Path, progress=None) -> Path:
    """Export ``models/dinov3.onnx`` (the descriptor slot) with a dynamic crop batch."""
    from torch.export import Dim

    t0 = time.perf_counter()
    desc = as_descriptor(descriptor)
    prep = desc.prep
    grid = prep["size"] // prep["patch"]
    meta = _metadata("dinov3", {"preprocessing": prep, "num_patches": grid * grid, "hidden_size": int(desc.info["dim"]),
                                "descriptor": {k: desc.info[k] for k in ("name", "source", "random_weights", "pool")}})
    path = export_graph(desc.graph, [example_crops(size=prep["size"])], Path(out_dir) / "models" / "dinov3.onnx",
                        DINOV3_INPUTS, DINOV3_OUTPUTS, {"pixel_values": {0: Dim("B", min=1, max=4096)}}, meta)
    if progress:
        progress("dinov3", time.perf_counter() - t0)
    return path
