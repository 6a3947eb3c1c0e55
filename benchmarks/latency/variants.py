"""The runtime pieces of each benchmark path, built inside its worker process, and the floor's network-only pass.

A "path" is one execution variant of the same detection pipeline on the same bundle and image
(``constants.PATH_KINDS``): ``clon`` (the torch-free runtime on onnxruntime), ``openvino`` (the same graphs on
OpenVINO), ``torch`` (the clon orchestration with each ONNX graph replaced by the torch module it was exported
from), ``reference`` / ``reference-eager`` (transformers' ``Sam3Model.forward`` once per prompt, sdpa or eager
attention; ``reference_torch``) and ``floor`` (the clon graphs' network calls alone, the lower bound of any
pipeline around them). The rows differ only in what executes the pipeline, so their ratios measure it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from clon.benchmarks.latency.constants import STAGES, BenchError
from clon.benchmarks.latency.stats import network_seconds
from clon.runtime.descriptors import DescriptorExtractor
from clon.runtime.preprocess import preprocess
from clon.runtime.proposals import Sam3Proposer, query_scores
from clon.runtime.sessions import SessionOptions
from clon.runtime.text_encoder import TOKENIZER_MEMBER, load_tokenizer


def session_options(spec: dict):
    return SessionOptions(providers=tuple(spec.get("providers") or ("cpu",)), threads=spec.get("threads"),
                          engine=spec.get("engine") or "onnxruntime", compute=spec.get("compute") or "auto",
                          fp32_graphs=tuple(spec.get("fp32_graphs") or ()))


def _graph_paths(bundle) -> dict[str, Path]:
    return {name: bundle.graph_path(name) for name in bundle.manifest.graphs}


def _load_torch_models(spec: dict, need_dinov3: bool = True):
    """The torch models matching the bundle: the same random build (kind + seed) or checkpoints."""
    from clon.export import models

    src = spec["models"]
    if src.get("random"):
        sam3 = models.build_random_sam3(src["random"], int(src.get("seed", 0)))
        dino = models.build_random_dinov3(src["random"], int(src.get("seed", 0))) if need_dinov3 else None
    else:
        if not src.get("sam3") or (need_dinov3 and not src.get("dinov3")):
            raise BenchError("the torch paths need the checkpoints the bundle was exported from: give --sam3 and --dinov3")
        sam3 = models.load_sam3(src["sam3"])
        dino = models.load_dinov3(src["dinov3"]) if need_dinov3 else None
    attention = spec.get("attention") or "sdpa"
    for m in (sam3, dino):  # the loaders export with eager; a PyTorch user runs transformers' default (sdpa)
        if m is not None:
            m.model.set_attn_implementation(attention)
            got = m.model.config._attn_implementation
            if got != attention:
                raise BenchError(f"{type(m.model).__name__}: asked for {attention!r} attention, transformers set {got!r}")
    device = spec.get("device", "cpu")
    sam3.model.to(device)
    if dino is not None:
        dino.model.to(device)
    return sam3, dino


def _sam3_preprocess(bundle):
    """The runtime's SAM 3 image preprocessing as ``rgb -> pixel_values [1,3,S,S]``."""
    prep = bundle.manifest.sam3
    return lambda rgb: preprocess(rgb, prep)


def build_path(spec: dict, bundle):
    """(proposer, descriptor extractor, extra objects to keep alive) for one path."""
    kind = spec["path"]
    options = session_options(spec)
    if kind == "clon":
        return Sam3Proposer.from_bundle(bundle, options), DescriptorExtractor.from_bundle(bundle, options), None
    from clon.benchmarks.latency.reference_torch import ReferenceSam3Proposer, torch_sessions

    import torch

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    sam3, dino = _load_torch_models(spec)
    paths = _graph_paths(bundle)
    sessions = torch_sessions(sam3.model if kind == "torch" else None, dino.model, paths)
    prep = bundle.manifest.descriptor
    descriptor = DescriptorExtractor(sessions["dinov3"], prep)
    if kind == "torch":
        arrays = bundle.arrays
        proposer = Sam3Proposer(sessions["sam3_vision"], sessions["sam3_decoder"], sessions["sam3_mask"],
                                arrays["prompt_features"], arrays["prompt_mask"], bundle.manifest.sam3)
        return proposer, descriptor, (sam3, dino)
    texts = [p.text for p in bundle.manifest.prompts]

    tokenizer = load_tokenizer(bundle.member_bytes(TOKENIZER_MEMBER))
    proposer = ReferenceSam3Proposer(sam3.model, tokenizer, texts, _sam3_preprocess(bundle), spec.get("reference_prompts"))
    return proposer, descriptor, (sam3, dino)


def floor_pass(proposer, descriptor, rgb, n_prompts: int, score_threshold: float, crops: np.ndarray) -> dict:
    """Network calls only (the proposer's own session calls), summed per stage."""
    stages = {k: 0.0 for k in STAGES}
    pixels = preprocess(rgb, proposer.prep)  # not network work: outside the floor
    t0 = time.perf_counter()
    feats = proposer.encode_image(pixels)
    stages["image_encoder"] = time.perf_counter() - t0
    hits = []
    for pid in range(n_prompts):
        t0 = time.perf_counter()
        dec = proposer.decode(feats, np.array([pid], np.int64))
        stages["prompt_decoding"] += time.perf_counter() - t0
        keep = query_scores(dec["pred_logits"], dec["presence_logits"])[0] > score_threshold
        if keep.any():
            hits.append((pid, dec, np.flatnonzero(keep)))
    for pid, dec, q in hits:  # one mask-head call per hit prompt, as the runtime does (its time is linear in prompts)
        t0 = time.perf_counter()
        proposer.mask_logits(feats, dec, np.array([0]), np.array([pid], np.int64), [q])
        stages["mask_decoding"] += time.perf_counter() - t0
    if len(crops):
        t0 = time.perf_counter()
        descriptor.run(crops)
        stages["descriptor"] = time.perf_counter() - t0
    stages["total"] = network_seconds(stages)
    return stages
