"""The end-to-end `clon export` pipeline: object set + models -> ONNX graphs -> parity -> one bundle."""

from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from clon.artifacts.object_set import load_object_set
from clon.errors import ClonError
from clon.fileio import check_output_dir

RANDOM_WARNING = "RANDOM WEIGHTS: this bundle's detections mean nothing; its timings are real."


@dataclass
class ExportOptions:
    sam3: str | None = None  # hub id or local dir
    dinov3: str | None = None
    descriptor: str = "dinov3"  # export/descriptor_backbones.py DESCRIPTORS
    random: str | None = None  # "tiny" | "full" | None (real weights)
    precision: str = "fp32"
    parity_tolerance: float | None = 1e-4  # None skips the check
    workdir: str | None = None
    seed: int = 0
    min_cosine: float | None = None  # precision gate bound; None = quantize.DESCRIPTOR_MIN_COSINE[precision]
    attention: str = "fused"  # = attention.DEFAULT_ATTENTION: "fused" (onnxruntime MultiHeadAttention) or "chunked"
    attn_chunk: int | None = 1024  # = sam3_onnx.DEFAULT_ATTN_CHUNK: query rows per chunked score block; None = unchunked

    def __post_init__(self) -> None:
        if self.random and (self.sam3 or self.dinov3):
            given = " and ".join(f"--{k} {getattr(self, k)}" for k in ("sam3", "dinov3") if getattr(self, k))
            raise ClonError(f"{given} and --random-{self.random} exclude each other: give checkpoints or random weights")
        missing = [flag for flag, need in (("--sam3", not self.sam3), ("--dinov3", self.descriptor == "dinov3" and not self.dinov3))
                   if need and not self.random]
        if missing:
            raise ClonError(f"give {' and '.join(f'{m} ID|DIR' for m in missing)} (hub id or local directory), "
                            "or one of --random-tiny/--random-full")


def _step(msg: str) -> float:
    print(f"[clon export] {msg}", file=sys.stderr, flush=True)
    return time.perf_counter()


def export_bundle(object_set_dir: str | Path, out_path: str | Path, opts: ExportOptions) -> Path:
    """One model in memory at a time: the descriptor is loaded, exported, checked and released before
    SAM 3 is loaded. Parity computes transformers' outputs (sdpa, 2 prompts at a time), frees the model,
    then runs the graphs one session at a time, so a model and a graph session are never in memory
    together (full size: peak RSS 5.7 GB, benchmarks/results/cpu_full/export_rss*.json)."""
    from clon.export.descriptor_backbones import get_descriptor
    from clon.export.dinov3_onnx import dinov3_preprocessing
    from clon.export.models import free_model, get_sam3
    from clon.export.graphs import export_descriptor_graph, export_sam3_graphs
    from clon.export.pack import pack_bundle
    from clon.export.parity import check_graphs, dinov3_cases, parity_tokenizer, sam3_cases
    from clon.export.sam3_onnx import sam3_preprocessing

    t0 = _step(f"reading object set {object_set_dir}")
    object_set = load_object_set(object_set_dir)  # fail fast on a bad set or work folder, before loading models
    if opts.workdir:
        check_output_dir(opts.workdir, "--workdir").mkdir(parents=True, exist_ok=True)
    if opts.random:
        what = "DINOv3" if opts.descriptor == "dinov3" else f"SAM 3 (descriptor: {opts.descriptor})"
        _step(f"building {opts.random} random-weight SAM 3{' and DINOv3' if opts.descriptor == 'dinov3' else ''} "
              f"({RANDOM_WARNING if opts.descriptor == 'dinov3' else what})")
    check = opts.parity_tolerance is not None
    parity: dict = {}
    with tempfile.TemporaryDirectory(prefix="clon-export-", dir=opts.workdir) as tmp:
        graph_dir = Path(opts.workdir) / "graphs" if opts.workdir else Path(tmp)
        dinov3 = get_descriptor(opts.descriptor, opts.dinov3, opts.random, opts.seed)  # the smaller model first: fail early
        _step(f"descriptor: {dinov3.info['name']} from {dinov3.info['source']}"
              f"{' (RANDOM weights)' if dinov3.info['random_weights'] else ' (real weights)'}")
        _step(f"exporting the descriptor graph ({opts.precision}) to {graph_dir}")
        described = export_descriptor_graph(dinov3, graph_dir, precision=opts.precision)
        cases = dinov3_cases(dinov3) if check else []
        descriptor_info, descriptor_prep = dinov3.info, dinov3_preprocessing(dinov3)
        free_model(dinov3, "graph")  # the torch module holds the model: freed before its graph's session and SAM 3
        if check:
            _step("parity of the descriptor graph: onnxruntime vs torch on the same inputs")
            parity.update(check_graphs(cases, described.graphs, opts.parity_tolerance, opts.precision))
        del cases

        sam3 = get_sam3(opts.sam3, opts.random, opts.seed)
        t = _step(f"exporting the SAM 3 graphs ({opts.precision}) to {graph_dir}")
        exported = export_sam3_graphs(sam3, graph_dir, precision=opts.precision, attention=opts.attention,
                                      attn_chunk=opts.attn_chunk)
        _step(f"exported {', '.join(exported.graphs)} in {time.perf_counter() - t:.1f} s")
        if check:
            t = _step("parity of the SAM 3 graphs: transformers' outputs, then each onnxruntime graph on the same inputs")
        cases = sam3_cases(sam3, parity_tokenizer(exported)) if check else []
        sam3_info, sam3_prep = sam3.info, sam3_preprocessing(sam3.model)
        free_model(sam3)  # before the graphs' sessions
        if check:
            parity.update(check_graphs(cases, exported.graphs, opts.parity_tolerance, opts.precision))
            worst = max((e for g in parity.values() for e in g.values()), default=0.0)
            _step(f"parity ok (max abs err {worst:.2e}) in {time.perf_counter() - t:.1f} s")
        del cases

        t = _step("precomputing prompt embeddings, template descriptors, cue weights; writing bundle")
        path = pack_bundle(
            object_set,
            {**exported.graphs, **described.graphs},
            out_path,
            model_info={"sam3": sam3_info, "descriptor": descriptor_info},
            tokenizer=exported.tokenizer,
            preprocessing={"sam3": sam3_prep, "dinov3": descriptor_prep},
            precision=opts.precision,
            parity=parity,
            reference_descriptor=described.fp32_graphs["dinov3"] if opts.precision != "fp32" else None,
            min_cosine=opts.min_cosine,
        )
        _step(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s total")
    if opts.random:
        _step(RANDOM_WARNING)
    return path
