"""Writes the ONNX graphs of a bundle: SAM 3 (4 graphs), DINOv3 and the tokenizer, at the requested precision."""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from clon.artifacts.manifest import SAM3_GRAPHS

from .dinov3_onnx import dinov3_preprocessing, export_dinov3
from .models import unwrap
from .quantize import check_precision, convert_graph
from .attention import DEFAULT_ATTENTION
from .sam3_onnx import DEFAULT_ATTN_CHUNK, export_sam3, sam3_preprocessing, save_tokenizer

ALL_GRAPHS = SAM3_GRAPHS + ("dinov3",)


@dataclass
class ExportedGraphs:
    graphs: dict[str, Path]  # name -> .onnx at ``precision`` (external data beside it)
    tokenizer: Path | None  # None for the descriptor graph alone
    precision: str = "fp32"
    fp32_graphs: dict[str, Path] = field(default_factory=dict)  # as exported, before conversion
    export_seconds: dict[str, float] = field(default_factory=dict)


def preprocessing_metadata(sam3, dinov3) -> dict:
    """Manifest ``preprocessing`` block: {"sam3": {size, mean, std, resize}, "dinov3": {...}}."""
    return {"sam3": sam3_preprocessing(_model(sam3)), "dinov3": dinov3_preprocessing(dinov3)}


def _model(obj):
    return unwrap(obj)


def _quiet_exporter() -> None:
    for name in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript", "onnx_ir"):
        logging.getLogger(name).setLevel(logging.ERROR)


def _progress(seconds: dict, verbose: bool):
    def progress(name, secs):
        seconds[name] = secs
        if verbose:
            print(f"[clon export]   {name}: exported in {secs:.1f} s", file=sys.stderr, flush=True)
    return progress


def _at_precision(fp32: dict[str, Path], out_dir: Path, precision: str, seconds: dict) -> dict[str, Path]:
    if precision == "fp32":
        return dict(fp32)
    graphs = {}
    for name, path in fp32.items():
        t0 = time.perf_counter()
        graphs[name] = convert_graph(path, out_dir / precision / "models" / path.name, precision)
        seconds[f"{name}:{precision}"] = time.perf_counter() - t0
    return graphs


def export_descriptor_graph(dinov3, out_dir: str | Path, precision: str = "fp32", verbose: bool = True) -> ExportedGraphs:
    """The ``dinov3`` slot's graph (any backbone of the descriptor seam) at ``precision``; no tokenizer."""
    check_precision(precision)
    _quiet_exporter()
    out_dir, seconds = Path(out_dir), {}
    fp32 = {"dinov3": export_dinov3(dinov3, out_dir / "fp32", progress=_progress(seconds, verbose))}
    return ExportedGraphs(graphs=_at_precision(fp32, out_dir, precision, seconds), tokenizer=None, precision=precision,
                          fp32_graphs=fp32, export_seconds=seconds)


def export_sam3_graphs(sam3, out_dir: str | Path, precision: str = "fp32", attention: str = DEFAULT_ATTENTION,
                       attn_chunk: int | None = DEFAULT_ATTN_CHUNK, verbose: bool = True) -> ExportedGraphs:
    """The four SAM 3 graphs and the tokenizer at ``precision`` (``sam3``: a ``LoadedSam3``)."""
    check_precision(precision)
    _quiet_exporter()
    out_dir, seconds = Path(out_dir), {}
    fp32 = export_sam3(_model(sam3), out_dir / "fp32", attention=attention, attn_chunk=attn_chunk,
                       progress=_progress(seconds, verbose))
    return ExportedGraphs(graphs=_at_precision(fp32, out_dir, precision, seconds), tokenizer=save_tokenizer(sam3.tokenizer, out_dir),
                          precision=precision, fp32_graphs=fp32, export_seconds=seconds)


def export_all(sam3, dinov3, out_dir: str | Path, precision: str = "fp32",
               attention: str = DEFAULT_ATTENTION, attn_chunk: int | None = DEFAULT_ATTN_CHUNK,
               verbose: bool = True) -> ExportedGraphs:
    """Export SAM 3 (4 graphs), DINOv3 and the tokenizer into ``out_dir``; convert to ``precision``.

    ``sam3``/``dinov3`` are the loaders' ``LoadedSam3``/``LoadedDinov3``. ``clon export`` calls the two
    halves separately, one model in memory at a time (``export/pipeline.py``).
    """
    a = export_sam3_graphs(sam3, out_dir, precision, attention, attn_chunk, verbose)
    b = export_descriptor_graph(dinov3, out_dir, precision, verbose)
    return ExportedGraphs(graphs={**a.graphs, **b.graphs}, tokenizer=a.tokenizer, precision=precision,
                          fp32_graphs={**a.fp32_graphs, **b.fp32_graphs}, export_seconds={**a.export_seconds, **b.export_seconds})
