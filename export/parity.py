"""Parity: every exported graph in onnxruntime against transformers on the same inputs.

The SAM 3 split graphs are checked against ``Sam3Model.forward`` itself (boxes, logits, presence and
the mask head over all queries), on a padded batch of prompts of different lengths, so the wrappers'
deviations (chunked attention, shared first layer, split mask head) are covered too. An error counts
relative to the output's range (max - min of the reference); export fails above the tolerance.
Each graph's case (feeds and torch outputs) is computed first, then the torch model is freed, then
the graphs run one session at a time: export never holds a model and a graph session at once.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clon.artifacts.manifest import GRAPH_SIGNATURES, SAM3_GRAPHS
from clon.errors import ClonError
from clon.runtime.sessions import make_session
from clon.runtime.text_encoder import load_tokenizer

from .models import unwrap
from .quantize import PRECISION_TOLERANCE, check_precision

PARITY_PHRASES = (
    "object",
    "small object",
    "red metal screw with hex head",
    "a",
    "blue plastic cup",
    " ".join(["long"] * 40),  # longer than 32 tokens: exercises truncation
)


PARITY_CHUNK = 2  # prompts per reference forward and per graph call (memory; the prompts are independent)


@contextmanager
def default_attention(model):
    """The reference forward with transformers' default attention (sdpa) instead of the eager attention
    the model is exported with: eager materialises [heads, 5184, 5184] scores per prompt at full size
    (17.7 GB peak for a full-size export, measured). The export wrappers replace attention anyway."""
    from transformers.utils import logging as hf_logging

    saved, level = model.config._attn_implementation, hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()  # SAM 3's unused geometry-encoder sub-config warns on every switch
    try:
        model.set_attn_implementation("sdpa")
        yield
    finally:
        model.set_attn_implementation(saved)
        hf_logging.set_verbosity(level)


class ParityError(ClonError):
    """An exported graph that does not reproduce the torch model within tolerance."""


def max_abs_err(ref: np.ndarray, got: np.ndarray) -> float:
    ref, got = np.asarray(ref, np.float64), np.asarray(got, np.float64)
    if ref.shape != got.shape:
        raise ParityError(f"shape mismatch: torch {ref.shape} vs onnxruntime {got.shape}")
    return float(np.max(np.abs(ref - got))) if ref.size else 0.0


def output_range(ref: np.ndarray) -> float:
    ref = np.asarray(ref, np.float64)
    if not ref.size:
        return 1.0
    return max(float(ref.max() - ref.min()), 1e-3 * float(np.abs(ref).max()), 1e-12)


def effective_tolerance(tolerance: float, precision: str) -> float:
    check_precision(precision)
    return tolerance if precision == "fp32" else max(tolerance, PRECISION_TOLERANCE[precision])


def check(report: dict, tolerance: float, ranges: dict) -> None:
    bad = [
        f"{g}.{o}: max abs err {e:.3g} > {tolerance:g} x range {ranges[g][o]:.3g}"
        for g, outs in report.items() for o, e in outs.items() if e > tolerance * ranges[g][o]
    ]
    if bad:
        raise ParityError("onnxruntime does not match transformers: " + "; ".join(bad))


def _session(path: Path, session_options=None):
    return make_session(Path(path), session_options)


@dataclass
class GraphCase:
    """One graph's parity case: its feeds (one per call) and the torch reference of each checked output,
    concatenated over the calls. Cases are computed with the torch model and checked after it is freed,
    so export holds the model or one graph session, never both (its peak memory)."""

    graph: str
    feeds: list[dict[str, np.ndarray]]
    reference: dict[str, np.ndarray]


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def sam3_cases(sam3, tokenizer, phrases=PARITY_PHRASES, seed: int = 0) -> list[GraphCase]:
    """The four SAM 3 graphs' cases: one image, a padded batch of prompts in chunks of PARITY_CHUNK."""
    import torch
    from transformers.models.sam3.modeling_sam3 import Sam3VisionEncoderOutput

    from .sam3_onnx import Sam3DecoderGraph, Sam3VisionGraph

    model = unwrap(sam3).eval()
    tok = tokenizer if tokenizer is not None else sam3.tokenizer
    size = int(model.config.vision_config.backbone_config.image_size)
    gen = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    img = np.stack([np.sin(6 * xx + c) * np.cos(4 * yy - c) for c in range(3)])  # smooth content + noise
    pixels = np.clip(img + 0.2 * gen.standard_normal(img.shape), -1, 1)[None].astype(np.float32)
    enc = tok.encode_batch(list(phrases))
    ids = np.array([e.ids for e in enc], np.int64)
    mask = np.array([e.attention_mask for e in enc], np.int64)
    p = len(phrases)
    chunks = [slice(s, s + PARITY_CHUNK) for s in range(0, p, PARITY_CHUNK)]

    with torch.no_grad(), default_attention(model):
        vis_t = [t.numpy() for t in Sam3VisionGraph(model)(torch.from_numpy(pixels))]
        text_t = model.text_projection(model.text_encoder(input_ids=torch.from_numpy(ids),
                                                          attention_mask=torch.from_numpy(mask)).last_hidden_state).numpy()

        # reference: the stock forward on the torch vision features of this image, broadcast over prompts
        def stock(c):
            n = len(range(p)[c])
            fpn = tuple(torch.from_numpy(v).expand(n, -1, -1, -1) for v in vis_t[:3])
            vis_embeds = Sam3VisionEncoderOutput(
                fpn_hidden_states=fpn + (fpn[-1],), fpn_position_encoding=(fpn[0], fpn[1], torch.from_numpy(vis_t[3]).expand(n, -1, -1, -1), fpn[-1])
            )
            out = model(vision_embeds=vis_embeds, input_ids=torch.from_numpy(ids[c]), attention_mask=torch.from_numpy(mask[c]))
            return [t.numpy() for t in (out.pred_boxes, out.pred_logits, out.presence_logits, out.pred_masks)]

        boxes, logits, presence, masks = (_cat(list(parts)) for parts in zip(*(stock(c) for c in chunks)))
        dec_in = {"fpn_2": vis_t[2], "pos_2": vis_t[3], "text_features": text_t, "text_mask": mask}
        decoder = Sam3DecoderGraph(model)

        def wrapped(c):  # the export wrapper's queries and memory, which the mask head takes
            return [t.numpy() for t in decoder(*(torch.from_numpy(v if k.startswith(("fpn", "pos")) else v[c])
                                                 for k, v in dec_in.items()))[3:]]

        queries, memory = (_cat(list(parts)) for parts in zip(*(wrapped(c) for c in chunks)))
        del decoder

    vision, text, decoder, mask_head = SAM3_GRAPHS
    mask_in = {"memory": memory, "text_features": text_t, "text_mask": mask, "queries": queries}
    return [
        GraphCase(vision, [{"pixel_values": pixels}], dict(zip(GRAPH_SIGNATURES[vision][1], vis_t))),
        GraphCase(text, [{"input_ids": ids, "attention_mask": mask}], {"text_features": text_t}),
        GraphCase(decoder, [{**dec_in, "text_features": text_t[c], "text_mask": mask[c]} for c in chunks],
                  {"pred_boxes": boxes, "pred_logits": logits, "presence_logits": presence, "queries": queries,
                   "memory": memory}),
        GraphCase(mask_head, [{"fpn_0": vis_t[0], "fpn_1": vis_t[1], **{k: v[c] for k, v in mask_in.items()}} for c in chunks],
                  {"pred_masks": masks}),
    ]


def dinov3_cases(descriptor, batch: int = 3, seed: int = 0) -> list[GraphCase]:
    """The descriptor graph's case (any backbone of ``export/descriptor_backbones.py``): a batch of example crops."""
    import torch

    from .descriptor_backbones import as_descriptor
    from .dinov3_onnx import example_crops

    desc = as_descriptor(descriptor)
    crops = example_crops(batch, seed + 1, size=desc.prep["size"])
    with torch.no_grad():
        cls_t, patch_t = (t.numpy() for t in desc.graph(crops))
    return [GraphCase("dinov3", [{"pixel_values": crops.numpy()}], {"cls_token": cls_t, "patch_tokens": patch_t})]


def graph_errors(cases: list[GraphCase], graphs: dict[str, Path], session_options=None) -> tuple[dict, dict]:
    """Return (report {graph: {output: max abs err}}, ranges) of ``graphs`` on ``cases``, one session at a time."""
    report, ranges = {}, {}
    for case in cases:
        session = _session(graphs[case.graph], session_options)
        names = GRAPH_SIGNATURES[case.graph][1]
        calls = [dict(zip(names, session.run(None, feed))) for feed in case.feeds]
        del session
        for name, ref in case.reference.items():
            got = _cat([call[name] for call in calls])
            report.setdefault(case.graph, {})[name] = max_abs_err(ref, got)
            ranges.setdefault(case.graph, {})[name] = output_range(ref)
        del calls
    return report, ranges


def dinov3_parity(descriptor, graph: Path, batch: int = 3, session_options=None, seed: int = 0):
    """(report, ranges) of the descriptor graph against its torch module."""
    return graph_errors(dinov3_cases(descriptor, batch, seed), {"dinov3": graph}, session_options)


def check_graphs(cases: list[GraphCase], graphs: dict[str, Path], tolerance: float = 1e-4, precision: str = "fp32",
                 session_options=None) -> dict:
    """Parity of ``graphs`` on ``cases``; raises ``ParityError`` above tolerance, returns the report for the
    manifest. fp16/int8 graphs are held to their precision's own bound (``quantize.PRECISION_TOLERANCE``)."""
    report, ranges = graph_errors(cases, graphs, session_options)
    check(report, effective_tolerance(tolerance, precision), ranges)
    return report


def parity_tokenizer(exported):
    """The exported tokenizer.json, read as the runtime will read it (or the tokenizer object given)."""
    tokenizer = getattr(exported, "tokenizer", None)
    if tokenizer is not None and not hasattr(tokenizer, "encode_batch"):
        tokenizer = load_tokenizer(tokenizer)
    return tokenizer


def run_parity(sam3, dinov3, exported, tolerance: float = 1e-4, precision: str | None = None,
               session_options=None, phrases=PARITY_PHRASES) -> dict:
    """Parity of every graph in ``exported`` (``ExportedGraphs`` or {name: path}) with both models in hand;
    ``clon export`` computes the cases and frees each model before ``check_graphs`` instead."""
    precision = precision or getattr(exported, "precision", "fp32")
    graphs = exported.graphs if hasattr(exported, "graphs") else dict(exported)
    cases = sam3_cases(sam3, parity_tokenizer(exported), phrases) if "sam3_vision" in graphs else []
    cases += dinov3_cases(dinov3) if "dinov3" in graphs else []
    return check_graphs(cases, graphs, tolerance, precision, session_options)
