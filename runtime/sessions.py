"""Sessions of the bundle's graphs: engine (onnxruntime, or OpenVINO for bf16 on AMX-class CPUs), execution
provider, threads and optimisation level chosen in one place."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
from dataclasses import dataclass, replace
from pathlib import Path

import onnxruntime as ort

from clon.artifacts.manifest import TEXT_LEN, BundleError
from clon.errors import ClonError
from clon.runtime.config import COMPUTE_CHOICES, ENGINES
from clon.runtime.openvino_engine import EngineError, OpenVINOSession

PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
}
OPT_LEVELS = {
    "none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


class ProviderError(ClonError):
    """A requested execution provider is not part of this onnxruntime build."""


@dataclass(frozen=True)
class SessionOptions:
    """How every graph of a bundle is run. ``threads=None`` lets onnxruntime use all cores.

    ``mem_arena`` is off by default: with onnxruntime's CPU arena each session keeps the peak of every
    run it has seen (the SAM 3 vision graph alone grows to 7.6 GB over two images at full size, against
    5.0 GB without the arena, and runs no slower without it).

    ``release_buffers`` (on by default): without the arena, glibc malloc still keeps freed buffers of
    up to 32 MB in its heaps, so after the vision graph the process holds ~2.5 GB it no longer uses and
    every later stage adds its own peak on top (34 prompts on a noise frame: 12.0 GB). With it, the
    first session sets glibc's mmap threshold to 1 MB (``mallopt(M_MMAP_THRESHOLD)``, process-wide): a
    large buffer is unmapped when freed. Measured at full size: peak 6.9 -> 5.3 GB, no slower.
    """

    providers: tuple[str, ...] = ("cpu",)
    threads: int | None = None
    opt_level: str = "all"
    mem_arena: bool = False
    release_buffers: bool = True
    engine: str = "onnxruntime"  # or "openvino" (runtime/openvino_engine.py)
    compute: str = "auto"  # openvino: "auto" (bf16 where the CPU has the units, else fp32), "fp32", "bf16"
    fp32_graphs: tuple[str, ...] = ()  # openvino bf16: graphs run in fp32 instead (those bf16 failed the gate on)

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ClonError(f"engine: expected one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.compute not in COMPUTE_CHOICES:
            raise ClonError(f"compute: expected one of {', '.join(COMPUTE_CHOICES)}, got {self.compute!r}")
        if self.engine == "onnxruntime" and self.compute != "auto":
            raise ClonError(f"compute {self.compute!r} needs engine 'openvino' (onnxruntime runs the bundle's own precision)")
        if self.opt_level not in OPT_LEVELS:
            raise ClonError(f"graph optimisation level {self.opt_level!r} is not one of {sorted(OPT_LEVELS)}")
        if self.threads is not None and self.threads < 1:
            raise ClonError(f"threads must be >= 1, got {self.threads}")
        if self.fp32_graphs and self.engine != "openvino":
            raise ClonError("fp32_graphs needs engine 'openvino' (onnxruntime runs the bundle's own precision)")

    def for_graph(self, graph: str) -> "SessionOptions":
        """The options one graph runs with: fp32 where it is among ``fp32_graphs``."""
        return replace(self, compute="fp32", fp32_graphs=()) if graph in self.fp32_graphs else self


def resolve_providers(names) -> list[str]:
    """Map aliases (cpu, cuda, tensorrt) to onnxruntime names; refuse ones this build lacks.

    CPU is always appended as the fallback for operators another provider does not cover.
    """
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    available = ort.get_available_providers()
    resolved: list[str] = []
    for name in names or ["cpu"]:
        full = PROVIDER_ALIASES.get(name.strip().lower(), name.strip())
        if full not in available:
            hint = " (install onnxruntime-gpu for CUDA/TensorRT)" if full in ("CUDAExecutionProvider", "TensorrtExecutionProvider") else ""
            raise ProviderError(
                f"execution provider {name!r} ({full}) is not available in this onnxruntime "
                f"{ort.__version__}; available: {', '.join(available)}{hint}"
            )
        if full not in resolved:
            resolved.append(full)
    if "CPUExecutionProvider" not in resolved:
        resolved.append("CPUExecutionProvider")
    return resolved


M_MMAP_THRESHOLD = -3  # glibc malloc.h
MMAP_THRESHOLD_BYTES = 1 << 20


@functools.cache
def release_large_buffers() -> bool:
    """Have glibc serve allocations >= 1 MB with mmap, so freed tensors go back to the OS at once (see
    ``SessionOptions.release_buffers``). False where the C library is not glibc (nothing changes)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False


def make_session(model: str | os.PathLike | bytes, options: SessionOptions | None = None) -> ort.InferenceSession:
    """Create an InferenceSession from a path (external data beside it) or serialized bytes."""
    options = options or SessionOptions()
    if options.release_buffers:
        release_large_buffers()
    if options.engine == "openvino":
        if isinstance(model, bytes):
            raise EngineError("engine 'openvino' runs graph files, not in-memory models")
        return OpenVINOSession(model, threads=options.threads, compute=options.compute)
    so = ort.SessionOptions()
    so.graph_optimization_level = OPT_LEVELS[options.opt_level]
    so.enable_cpu_mem_arena = bool(options.mem_arena)
    if options.threads:
        so.intra_op_num_threads = options.threads
        so.inter_op_num_threads = 1
    so.log_severity_level = 3
    src = model if isinstance(model, bytes) else str(Path(model))
    try:
        return ort.InferenceSession(src, sess_options=so, providers=resolve_providers(options.providers))
    except ProviderError:
        raise
    except Exception as exc:  # onnxruntime raises its own exception types with the reason inside
        where = "in-memory model" if isinstance(model, bytes) else str(model)
        raise ClonError(f"onnxruntime could not load {where}: {exc}") from exc


def bundle_session(bundle, graph: str, options: SessionOptions | None = None) -> ort.InferenceSession:
    """A session of one of ``bundle``'s graphs, refused unless its input/output names are the contract's
    and its static dimensions agree with the manifest and the arrays (a graph swapped for another one,
    or arrays of another export, fail here, not with a shape error mid-detection)."""
    session = make_session(bundle.graph_path(graph), (options or SessionOptions()).for_graph(graph))
    spec = bundle.manifest.graphs[graph]
    got = (tuple(i.name for i in session.get_inputs()), tuple(o.name for o in session.get_outputs()))
    if got != (spec.inputs, spec.outputs):
        raise BundleError(f"{bundle.path}: graph {graph!r} ({spec.member}) has signature {list(got[0])} -> {list(got[1])}, "
                          f"expected {list(spec.inputs)} -> {list(spec.outputs)}")
    check_graph_dims(bundle, graph, session)
    return session


def expected_dims(bundle, graph: str) -> dict[tuple[str, str], tuple[tuple[int | None, str], ...]]:
    """{(input|output, tensor): ((size or None for any, where the size comes from), ...)} per axis, of the
    tensors of ``graph`` whose sizes the bundle fixes: the crop/image sides of the preprocessing blocks,
    the descriptor channels D (= the template descriptors'), the text length and the prompt features' D."""
    m = bundle.manifest
    if graph == "dinov3":
        s, n = m.descriptor.size, m.descriptor.grid ** 2
        side = (s, "preprocessing.dinov3.size")
        dim = (int(bundle.array_shapes()["template_cls"][-1]), "the template descriptors' channels (template_cls)")
        return {("input", "pixel_values"): ((None, ""), (3, "RGB"), side, side),
                ("output", "cls_token"): ((None, ""), dim),
                ("output", "patch_tokens"): ((None, ""), (n, "the patch grid of preprocessing.dinov3 size/patch"), dim)}
    if graph == "sam3_vision":
        side = (m.sam3.size, "preprocessing.sam3.size")
        return {("input", "pixel_values"): ((None, ""), (3, "RGB"), side, side)}
    if graph not in ("sam3_text", "sam3_decoder", "sam3_mask"):
        return {}
    shapes = bundle.array_shapes()
    length = (TEXT_LEN, "the text length")
    features = (None, "")
    if "prompt_features" in shapes:
        features = (int(shapes["prompt_features"][-1]), "the prompt_features channels of the bundle's arrays")
    if graph == "sam3_text":
        return {("input", "input_ids"): ((None, ""), length), ("input", "attention_mask"): ((None, ""), length),
                ("output", "text_features"): ((None, ""), length, features)}
    return {("input", "text_features"): ((None, ""), length, features), ("input", "text_mask"): ((None, ""), length)}


def check_graph_dims(bundle, graph: str, session) -> None:
    """Refuse a graph whose declared static sizes differ from what the bundle feeds it or expects of it.
    Symbolic (dynamic) axes are left to the run (the descriptor compares its outputs with the manifest
    on every run, ``DescriptorExtractor.run``)."""
    args = {("input", a.name): a for a in session.get_inputs()} | {("output", a.name): a for a in session.get_outputs()}
    for (kind, name), want in expected_dims(bundle, graph).items():
        arg = args.get((kind, name))
        shape = list(getattr(arg, "shape", None) or [])
        if not shape:
            continue  # rank unknown: nothing declared to compare
        if len(shape) != len(want):
            raise BundleError(f"{bundle.path}: graph {graph!r} {kind} {name!r} has {len(shape)} axes {shape}, "
                              f"expected {len(want)}")
        for axis, (got, (size, source)) in enumerate(zip(shape, want)):
            if size is not None and isinstance(got, int) and not isinstance(got, bool) and got > 0 and got != size:
                raise BundleError(f"{bundle.path}: graph {graph!r} {kind} {name!r} axis {axis} is {got}, but "
                                  f"{source} is {size}: the graph and the manifest/arrays come from different exports")
