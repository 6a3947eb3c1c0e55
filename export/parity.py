"""Parity: every exported graph in onnxruntime against transformers on the same inputs.

The SAM 3 split graphs are checked against ``Sam3Model.forward`` itself (boxes, logits, presence and
the mask head over all queries), on a padded batch of prompts of different lengths, so the wrappers'
deviations (chunked attention, shared first layer, split mask head) are covered too. An error counts
relative to the output's range (max - min of the reference); export fails above the tolerance.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np

from clon.errors import ClonError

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
    from clon.runtime.sessions import make_session

    return make_session(Path(path), session_options)


def sam3_parity(sam3, graphs: dict[str, Path], tokenizer, phrases=PARITY_PHRASES, session_options=None, seed: int = 0):
    """Return (report {graph: {output: err}}, ranges) for the four SAM 3 graphs."""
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
    report, ranges = {}, {}

    def add(graph, name, ref, got):
        report.setdefault(graph, {})[name] = max_abs_err(ref, got)
        ranges.setdefault(graph, {})[name] = output_range(ref)

    chunks = [slice(s, s + PARITY_CHUNK) for s in range(0, p, PARITY_CHUNK)]

    def cat(parts):
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    with torch.no_grad(), default_attention(model):
        vis_t = [t.numpy() for t in Sam3VisionGraph(model)(torch.from_numpy(pixels))]
        vis_o = _session(graphs["sam3_vision"], session_options).run(None, {"pixel_values": pixels})
        for n, r, g in zip(("fpn_0", "fpn_1", "fpn_2", "pos_2"), vis_t, vis_o):
            add("sam3_vision", n, r, g)
        del vis_o

        text_t = model.text_projection(model.text_encoder(input_ids=torch.from_numpy(ids),
                                                          attention_mask=torch.from_numpy(mask)).last_hidden_state)
        text_t = text_t.numpy()
        (text_o,) = _session(graphs["sam3_text"], session_options).run(None, {"input_ids": ids, "attention_mask": mask})
        add("sam3_text", "text_features", text_t, text_o)

        # reference: the stock forward on the torch vision features of this image, broadcast over prompts
        def stock(c):
            n = len(range(p)[c])
            fpn = tuple(torch.from_numpy(v).expand(n, -1, -1, -1) for v in vis_t[:3])
            vis_embeds = Sam3VisionEncoderOutput(
                fpn_hidden_states=fpn + (fpn[-1],), fpn_position_encoding=(fpn[0], fpn[1], torch.from_numpy(vis_t[3]).expand(n, -1, -1, -1), fpn[-1])
            )
            out = model(vision_embeds=vis_embeds, input_ids=torch.from_numpy(ids[c]), attention_mask=torch.from_numpy(mask[c]))
            return [t.numpy() for t in (out.pred_boxes, out.pred_logits, out.presence_logits, out.pred_masks)]

        ref = [cat(parts) for parts in zip(*(stock(c) for c in chunks))]
        dec_in = {"fpn_2": vis_t[2], "pos_2": vis_t[3], "text_features": text_t, "text_mask": mask}
        decoder = _session(graphs["sam3_decoder"], session_options)
        dec_o = [cat(parts) for parts in zip(*(decoder.run(None, {**dec_in, "text_features": text_t[c], "text_mask": mask[c]})
                                                for c in chunks))]
        del decoder
        for name, r, g in zip(("pred_boxes", "pred_logits", "presence_logits"), ref[:3], dec_o[:3]):
            add("sam3_decoder", name, r, g)
        q_t, mem_t = Sam3DecoderGraph(model)(*(torch.from_numpy(dec_in[k]) for k in dec_in))[3:]
        add("sam3_decoder", "queries", q_t.numpy(), dec_o[3])
        add("sam3_decoder", "memory", mem_t.numpy(), dec_o[4])
        del dec_o

        mask_in = {"fpn_0": vis_t[0], "fpn_1": vis_t[1], "memory": mem_t.numpy(), "text_features": text_t,
                   "text_mask": mask, "queries": q_t.numpy()}
        head = _session(graphs["sam3_mask"], session_options)
        masks = cat([head.run(None, {k: (v if k.startswith("fpn") else v[c]) for k, v in mask_in.items()})[0] for c in chunks])
        add("sam3_mask", "pred_masks", ref[3], masks)
    return report, ranges


def dinov3_parity(descriptor, graph: Path, batch: int = 3, session_options=None, seed: int = 0):
    """The descriptor graph (any backbone of ``export/descriptors.py``) against its torch module."""
    import torch

    from .descriptors import as_descriptor
    from .dinov3_onnx import example_crops

    desc = as_descriptor(descriptor)
    crops = example_crops(batch, seed + 1, size=desc.prep["size"])
    with torch.no_grad():
        cls_t, patch_t = (t.numpy() for t in desc.graph(crops))
    cls_o, patch_o = _session(graph, session_options).run(None, {"pixel_values": crops.numpy()})
    report = {"dinov3": {"cls_token": max_abs_err(cls_t, cls_o), "patch_tokens": max_abs_err(patch_t, patch_o)}}
    ranges = {"dinov3": {"cls_token": output_range(cls_t), "patch_tokens": output_range(patch_t)}}
    return report, ranges


def run_parity(sam3, dinov3, exported, tolerance: float = 1e-4, precision: str | None = None,
               session_options=None, phrases=PARITY_PHRASES) -> dict:
    """Parity of every graph in ``exported`` (``ExportedGraphs``); raises ``ParityError`` above tolerance.

    Returns {graph: {output: max_abs_err}} for the manifest. fp16/int8 graphs are held to their
    precision's own bound (see ``quantize.PRECISION_TOLERANCE``).
    """
    precision = precision or getattr(exported, "precision", "fp32")
    graphs = exported.graphs if hasattr(exported, "graphs") else dict(exported)
    tokenizer = getattr(exported, "tokenizer", None)
    if tokenizer is not None and not hasattr(tokenizer, "encode_batch"):
        from clon.runtime.text import load_tokenizer

        tokenizer = load_tokenizer(tokenizer)  # the exported tokenizer.json, as the runtime will read it
    report, ranges = {}, {}
    if "sam3_vision" in graphs:
        r, g = sam3_parity(sam3, graphs, tokenizer, phrases, session_options)
        report.update(r)
        ranges.update(g)
    if "dinov3" in graphs:
        r, g = dinov3_parity(dinov3, graphs["dinov3"], session_options=session_options)
        report.update(r)
        ranges.update(g)
    check(report, effective_tolerance(tolerance, precision), ranges)
    return report
