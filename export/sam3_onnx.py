"""SAM 3 -> four ONNX graphs: vision (once per image), text (once per phrase), decoder (batched over
prompts) and mask head (only for prompts/queries that survive the score threshold).

The wrappers re-use the transformers submodules and reproduce ``Sam3Model.forward`` for text prompts;
deliberate deviations keep the per-prompt cost down, all exact up to float rounding:

* attention goes through :func:`clon.export.attention.attend`: fused flash attention (onnxruntime
  ``MultiHeadAttention``) in the ViT backbone and the DETR encoder's self-attention by default, or
  chunked softmax with standard ops (``attention="chunked"``);
* the text-conditioned DETR encoder's first self-attention does not depend on the prompt yet: it runs
  once for the image and is then broadcast over the P prompts;
* the mask head (prompt cross-attention, pixel decoder, instance projection, query dot product) is its
  own graph, run for the kept queries only; the semantic-seg head is not exported (unused).
"""

from __future__ import annotations

import gc
import json
import time
import types
import warnings
from contextlib import contextmanager, nullcontext
from pathlib import Path

import torch
from torch import nn

from clon.errors import ClonError

from clon.artifacts.manifest import GRAPH_SIGNATURES, SAM3_MEAN, SAM3_STD, TEXT_LEN

from .attention import DEFAULT_ATTENTION, attend, attend_tokens, exporting, translation_table

OPSET = 18
EXTERNAL_DATA_BYTES = 1 << 30  # params above ~1 GB go to a .data file (the protobuf limit is 2 GB)
DEFAULT_ATTN_CHUNK = 1024

VISION_OUTPUTS = GRAPH_SIGNATURES["sam3_vision"][1]
TEXT_INPUTS, TEXT_OUTPUTS = GRAPH_SIGNATURES["sam3_text"]
DECODER_INPUTS, DECODER_OUTPUTS = GRAPH_SIGNATURES["sam3_decoder"]
MASK_INPUTS, MASK_OUTPUTS = GRAPH_SIGNATURES["sam3_mask"]


class ExportError(ClonError):
    """A graph that failed to export or to reproduce the torch model."""


# ------------------------------------------------------------------------------------ attention
def _additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """[B, L] valid mask -> [B, 1, 1, L] additive bias (0 valid, dtype-min padding), as transformers' eager."""
    valid = mask.to(torch.bool)[:, None, None, :]
    return torch.zeros(valid.shape, dtype=dtype, device=mask.device).masked_fill(~valid, torch.finfo(dtype).min)


def lean_attention(attn, query, key, value, bias=None) -> torch.Tensor:
    """``Sam3Attention.forward`` (DETR encoder, mask head) through :func:`attend`."""
    b, lq, _ = query.shape
    lk = key.shape[1]
    h, d = attn.num_attention_heads, attn.head_dim
    q = attn.q_proj(query).view(b, lq, h, d).transpose(1, 2)
    k = attn.k_proj(key).view(b, lk, h, d).transpose(1, 2)
    v = attn.v_proj(value).view(b, lk, h, d).transpose(1, 2)
    out = attend(q, k, v, attn.scaling, bias)
    return attn.o_proj(out.transpose(1, 2).reshape(b, lq, h * d))


def vit_attention_forward(self, hidden_states, position_embeddings, **kwargs):
    """``Sam3ViTRoPEAttention.forward`` with q/k/v kept token-major, [B, L, heads, d].

    The stock forward transposes q/k/v to [B, heads, L, d] for the rotary embedding and the fused
    attention transposes them back, 5 full-tensor copies per layer; here the rotary cos/sin broadcast
    over the heads and the tokens go to :func:`attend_tokens` as they are (one full-size windowed layer's
    rotary part in onnxruntime: 44 ms, 73 ms with the transposes). Same arithmetic as the stock forward (parity checks it).
    """
    from transformers.models.sam3.modeling_sam3 import rotate_pairwise

    b, height, width, _ = hidden_states.shape
    length, h, d = height * width, self.num_attention_heads, self.head_dim
    cos, sin = (t.reshape(-1, length, 1, d) for t in position_embeddings)  # [1, L, d] -> [1, L, 1, d]

    def project(linear):
        return linear(hidden_states).view(b, length, h, d)

    q, k = (t * cos + rotate_pairwise(t) * sin for t in (project(self.q_proj), project(self.k_proj)))
    out = attend_tokens(q, k, project(self.v_proj), self.scaling)
    return self.o_proj(out.reshape(b, height, width, h * d)), None


@contextmanager
def vision_attention(sam3):
    """The ViT backbone's attention as :func:`vit_attention_forward` while its graph is exported (its
    global layers attend over all g^2 = 5184 tokens at full size: [16, 5184, 5184] scores, 1.7 GB per
    layer, unfused). Set on the backbone's attention modules only, and only while exporting, so parity
    compares against the stock model."""
    modules = [m for m in sam3.vision_encoder.modules() if type(m).__name__ == "Sam3ViTRoPEAttention"]
    for m in modules:
        m.forward = types.MethodType(vit_attention_forward, m)
    try:
        yield
    finally:
        for m in modules:
            del m.forward  # back to the class's forward


# ------------------------------------------------------------------------------------- wrappers
class Sam3VisionGraph(nn.Module):
    """pixels [1,3,S,S] -> FPN levels 0-2 (4g, 2g, g) and the sine position encoding of level 2."""

    def __init__(self, sam3):
        super().__init__()
        self.vision = sam3.vision_encoder

    def forward(self, pixel_values):
        out = self.vision(pixel_values)
        fpn, pos = out.fpn_hidden_states, out.fpn_position_encoding
        return fpn[0], fpn[1], fpn[2], pos[2]


class Sam3TextGraph(nn.Module):
    """CLIP ids/mask [P,32] -> text_projection(last_hidden_state) [P,32,256] (the detector's prompt tokens)."""

    def __init__(self, sam3):
        super().__init__()
        self.text = sam3.text_encoder
        self.proj = sam3.text_projection

    def forward(self, input_ids, attention_mask):
        hidden = self.text(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
        return self.proj(hidden)


class Sam3DecoderGraph(nn.Module):
    """One image's level-2 features (batch 1) + P prompts -> boxes, logits, presence, queries, memory."""

    def __init__(self, sam3):
        super().__init__()
        self.encoder = sam3.detr_encoder
        self.decoder = sam3.detr_decoder
        self.scoring = sam3.dot_product_scoring

    def _encode(self, fpn_2, pos_2, text_features, text_mask):
        """Text-conditioned DETR encoder (``Sam3DetrEncoder`` + layers), prompt-independent work done once."""
        p = text_features.shape[0]
        vision = fpn_2.flatten(2).transpose(1, 2)  # [1, g^2, C]
        pos = pos_2.flatten(2).transpose(1, 2)
        bias = _additive_mask(text_mask, text_features.dtype)
        hidden = vision
        for i, layer in enumerate(self.encoder.layers):
            residual = hidden
            x = layer.layer_norm1(hidden)
            xp = x + pos
            x = lean_attention(layer.self_attn, xp, xp, x)
            hidden = x + residual
            if i == 0:  # up to here nothing depended on the prompt: broadcast now
                hidden = hidden.expand(p, -1, -1)
            residual = hidden
            x = layer.layer_norm2(hidden)
            x = lean_attention(layer.cross_attn, x, text_features, text_features, bias=bias)
            hidden = x + residual
            residual = hidden
            hidden = layer.mlp(layer.layer_norm3(hidden)) + residual
        return hidden, pos.expand(p, -1, -1)

    def forward(self, fpn_2, pos_2, text_features, text_mask):
        mask_bool = text_mask.to(torch.bool)
        memory, pos = self._encode(fpn_2, pos_2, text_features, text_mask)
        g_h, g_w = fpn_2.shape[-2], fpn_2.shape[-1]
        spatial_shapes = torch.tensor([[g_h, g_w]], dtype=torch.long, device=fpn_2.device)
        dec = self.decoder(
            vision_features=memory,
            text_features=text_features,
            vision_pos_encoding=pos,
            text_mask=mask_bool,
            spatial_shapes=spatial_shapes,
        )
        inter = dec.intermediate_hidden_states[-1:]  # last layer only: what Sam3Model.forward returns
        offsets = self.decoder.box_head(inter)
        ref = dec.reference_boxes[-1:]
        boxes = (_inverse_sigmoid(ref) + offsets).sigmoid()
        cx, cy, w, h = boxes.unbind(-1)
        boxes_xyxy = torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)[0]
        logits = self.scoring(decoder_hidden_states=inter, text_features=text_features, text_mask=mask_bool)
        logits = logits[0].squeeze(-1)
        presence = dec.presence_logits[-1]
        return boxes_xyxy, logits, presence, inter[0], memory


def _inverse_sigmoid(x, eps: float = 1e-3):
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class Sam3MaskGraph(nn.Module):
    """Mask head for M prompts x K queries: prompt cross-attn on the memory, pixel decoder, dot product.

    fpn_0/fpn_1 are the image's (batch 1, broadcast); memory/text/queries are per selected prompt.
    """

    def __init__(self, sam3):
        super().__init__()
        self.head = sam3.mask_decoder

    def forward(self, fpn_0, fpn_1, memory, text_features, text_mask, queries):
        head = self.head
        bias = _additive_mask(text_mask, text_features.dtype)
        normed = head.prompt_cross_attn_norm(memory)
        memory = memory + lean_attention(head.prompt_cross_attn, normed, text_features, text_features, bias=bias)
        m, _, c = memory.shape
        g_h, g_w = fpn_1.shape[-2] // 2, fpn_1.shape[-1] // 2
        coarse = memory[:, : g_h * g_w].transpose(1, 2).reshape(m, c, g_h, g_w)
        pixel = head.pixel_decoder([fpn_0, fpn_1, coarse])  # broadcasting adds the batch-1 skips
        inst = head.instance_projection(pixel)
        emb = head.mask_embedder(queries)
        return torch.einsum("bqc,bchw->bqhw", emb, inst)


# --------------------------------------------------------------------------------------- export
def sam3_preprocessing(sam3) -> dict:
    size = int(sam3.config.vision_config.backbone_config.image_size)
    return {"size": size, "mean": list(SAM3_MEAN), "std": list(SAM3_STD), "resize": "squash-bilinear-antialias"}


def _metadata(name: str, extra: dict) -> dict[str, str]:
    return {"clon.graph": name, **{f"clon.{k}": json.dumps(v) for k, v in extra.items()}}


def export_graph(module, args, path: Path, input_names, output_names, dynamic_shapes, metadata: dict,
                 external: bool | None = None) -> Path:
    """Dynamo-export ``module`` at opset 18 (+ com.microsoft inside ``attention.exporting("fused")``);
    external data only above ~1 GB of parameters."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n_bytes = sum(p.numel() * p.element_size() for p in module.parameters())
    if external is None:
        external = n_bytes > EXTERNAL_DATA_BYTES

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            prog = torch.onnx.export(
                module, tuple(args), None, dynamo=True, opset_version=OPSET, input_names=list(input_names),
                output_names=list(output_names), dynamic_shapes=dynamic_shapes, external_data=external,
                custom_translation_table=translation_table(), verbose=False,
            )
        except Exception as exc:  # exporter failures are many types; name the graph
            raise ExportError(f"{path.name}: ONNX export failed ({type(exc).__name__}: {str(exc)[:300]})") from exc
    prog.model.metadata_props.update(metadata)
    tmp = path.with_name(path.name + ".tmp")
    prog.save(str(tmp), external_data=external)
    if external:
        data_tmp = Path(str(tmp) + ".data")
        if data_tmp.exists():  # the graph refers to its data file by name: re-point it, then rename both
            import onnx

            m = onnx.load(str(tmp), load_external_data=False)
            for t in _all_tensors(m):
                for e in t.external_data:
                    if e.key == "location" and e.value == data_tmp.name:
                        e.value = path.name + ".data"
            onnx.save(m, str(tmp))
            data_tmp.replace(path.with_name(path.name + ".data"))
    tmp.replace(path)
    forget_rewriter_graphs()
    return path


def forget_rewriter_graphs() -> None:
    """Drop the graph that onnxscript's rewrite rules last matched.

    Each module-level rule's ``SimplePatternMatcher`` keeps ``_graph``, ``_tracer`` and ``_match`` after it ran
    (``onnxscript/rewriter/_matcher.py``). That graph's values wrap the exported module's parameters, which
    are views of the checkpoint file that ``from_pretrained`` maps as one piece: one kept parameter kept all
    of SAM 3 resident after the model was freed (3 GB at full size, measured)."""
    from onnxscript.rewriter._matcher import PatternMatcher

    for obj in gc.get_objects():
        if issubclass(type(obj), PatternMatcher):  # each match sets these again before use
            for attr in ("_graph", "_tracer", "_match"):
                vars(obj).pop(attr, None)
            obj._current_node = None


def _all_tensors(model):
    yield from model.graph.initializer
    for node in model.graph.node:
        for a in node.attribute:
            if a.HasField("t"):
                yield a.t


def example_inputs(sam3, num_prompts: int = 2, num_queries: int = 3):
    """Deterministic example tensors for export and parity (shapes from the config)."""
    c = sam3.config
    size = int(c.vision_config.backbone_config.image_size)
    g = size // int(c.vision_config.backbone_config.patch_size)
    d = int(c.detr_encoder_config.hidden_size)
    gen = torch.Generator().manual_seed(0)
    pixels = torch.rand(1, 3, size, size, generator=gen) * 2 - 1
    ids = torch.randint(2, int(c.text_config.vocab_size), (num_prompts, TEXT_LEN), generator=gen)
    mask = torch.ones(num_prompts, TEXT_LEN, dtype=torch.long)
    mask[:, TEXT_LEN // 2 :] = 0
    return {
        "pixel_values": pixels, "input_ids": ids, "attention_mask": mask,
        "fpn_0": torch.randn(1, d, 4 * g, 4 * g, generator=gen), "fpn_1": torch.randn(1, d, 2 * g, 2 * g, generator=gen),
        "fpn_2": torch.randn(1, d, g, g, generator=gen), "pos_2": torch.randn(1, d, g, g, generator=gen),
        "text_features": torch.randn(num_prompts, TEXT_LEN, d, generator=gen), "text_mask": mask,
        "memory": torch.randn(num_prompts, g * g, d, generator=gen),
        "queries": torch.randn(num_prompts, num_queries, d, generator=gen),
    }


def export_sam3(sam3, out_dir: Path, attention: str = DEFAULT_ATTENTION, attn_chunk: int | None = DEFAULT_ATTN_CHUNK,
                progress=None) -> dict[str, Path]:
    """Export the four SAM 3 graphs into ``out_dir/models``; returns {graph name: .onnx path}.

    ``attention``: "fused" or "chunked" (see :mod:`clon.export.attention`); ``attn_chunk``: query rows
    per score block where attention is chunked.
    """
    from torch.export import Dim

    out_dir = Path(out_dir)
    sam3 = sam3.eval()
    prep = sam3_preprocessing(sam3)
    c = sam3.config
    g = prep["size"] // int(c.vision_config.backbone_config.patch_size)
    info = {"preprocessing": prep, "grid": g, "num_queries": int(c.detr_decoder_config.num_queries),
            "text_len": TEXT_LEN, "hidden_size": int(c.detr_encoder_config.hidden_size),
            "attention": attention, "attn_chunk": attn_chunk}
    ex = example_inputs(sam3)
    P, M, K = Dim("P", min=1, max=4096), Dim("M", min=1, max=4096), Dim("K", min=1, max=4096)
    specs = {
        "sam3_vision": (Sam3VisionGraph(sam3), ("pixel_values",), VISION_OUTPUTS, None),
        "sam3_text": (Sam3TextGraph(sam3), TEXT_INPUTS, TEXT_OUTPUTS,
                      {"input_ids": {0: P}, "attention_mask": {0: P}}),
        "sam3_decoder": (Sam3DecoderGraph(sam3), DECODER_INPUTS, DECODER_OUTPUTS,
                         {"fpn_2": None, "pos_2": None, "text_features": {0: P}, "text_mask": {0: P}}),
        "sam3_mask": (Sam3MaskGraph(sam3), MASK_INPUTS, MASK_OUTPUTS,
                      {"fpn_0": None, "fpn_1": None, "memory": {0: M}, "text_features": {0: M},
                       "text_mask": {0: M}, "queries": {0: M, 1: K}}),
    }
    paths = {}
    for name, (module, ins, outs, dyn) in specs.items():
        t0 = time.perf_counter()
        with exporting(attention, attn_chunk), vision_attention(sam3) if name == "sam3_vision" else nullcontext():
            paths[name] = export_graph(module.eval(), [ex[k] for k in ins], out_dir / "models" / f"{name}.onnx",
                                       ins, outs, dyn, _metadata(name, info))
        if progress:
            progress(name, time.perf_counter() - t0)
    return paths


def save_tokenizer(tokenizer, out_dir: Path) -> Path:
    """``tokenizer/tokenizer.json`` with padding/truncation to 32 baked in (the runtime just encodes)."""
    path = Path(out_dir) / "tokenizer" / "tokenizer.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tokenizer.save(str(tmp))
    tmp.replace(path)
    return path
