"""Attention as the exported SAM 3 graphs compute it.

``attend`` is the one attention call of the export wrappers. While a graph is exported it becomes

* ``fused`` (default): one onnxruntime ``com.microsoft.MultiHeadAttention`` node per attention. Its CPU
  kernel is tiled flash attention (MLAS ``MlasFlashAttention``, onnxruntime
  ``contrib_ops/cpu/bert/multihead_attention.cc``): the [heads, Lq, Lk] scores never exist in memory,
  which is what the ViT's global layers (Lk = 5184 at full size) and the DETR encoder's per-prompt
  self-attention (5184 tokens) spend their time on otherwise. Used where there is no additive bias;
  the text cross-attention (Lk = 32, padding bias) stays chunked softmax, which is cheap there.
* ``chunked``: softmax(q k^T * scale + bias) v in blocks of ``chunk`` query rows, standard ONNX ops only
  (for engines without the contrib op).

Outside an export (the benchmark's torch paths) it is ``torch.nn.functional.scaled_dot_product_attention``,
what a PyTorch user gets by default.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
import torch.nn.functional as F

from clon.errors import ClonError

ATTENTION_MODES = ("fused", "chunked")
DEFAULT_ATTENTION = "fused"
_export_mode: dict = {"mode": None, "chunk": None}  # set only inside ``exporting``


@torch.library.custom_op("clon::fused_attention", mutates_args=())
def fused_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, num_heads: int, scale: float) -> torch.Tensor:
    """[B, L, heads*d] q/k/v -> [B, Lq, heads*d]: the contract of ``MultiHeadAttention`` (3-D inputs)."""
    b, lq, e = q.shape
    d = e // num_heads

    def heads(t):
        return t.view(b, t.shape[1], num_heads, d).transpose(1, 2)

    out = F.scaled_dot_product_attention(heads(q), heads(k), heads(v), scale=scale)
    return out.transpose(1, 2).reshape(b, lq, e)


@fused_attention.register_fake
def _(q, k, v, num_heads, scale):
    return torch.empty_like(q)


def _mha_translation():
    """``clon::fused_attention`` -> ``com.microsoft.MultiHeadAttention`` for the dynamo exporter."""
    import onnxscript
    from onnx.defs import OpSchema

    schema = OpSchema(
        "MultiHeadAttention", "com.microsoft", 1,
        doc="onnxruntime contrib MultiHeadAttention, 3-D query/key/value, no mask or bias",
        inputs=[OpSchema.FormalParameter(n, "T") for n in ("query", "key", "value")],
        outputs=[OpSchema.FormalParameter("output", "T")],
        type_constraints=[("T", ["tensor(float)", "tensor(float16)"], "")],
        attributes=[OpSchema.Attribute("num_heads", OpSchema.AttrType.INT, "number of heads"),
                    OpSchema.Attribute("scale", OpSchema.AttrType.FLOAT, "scale applied to q k^T")],
    )
    mha = onnxscript.values.Op(onnxscript.values.Opset("com.microsoft", 1), "MultiHeadAttention", op_schema=schema)

    def translate(q, k, v, num_heads: int, scale: float):
        return mha(q, k, v, num_heads=num_heads, scale=scale)

    return {torch.ops.clon.fused_attention.default: translate}


def _gelu_translation():
    """``aten.gelu`` (exact) as x * (1 + erf(x / sqrt 2)) * 0.5, in that order: the pattern onnxruntime's
    GeluFusion turns into one Gelu kernel (``core/optimizer/gelu_fusion.cc``, its pattern 2). The
    exporter's own order, 0.5 * (1 + erf) first, is not fused and costs 5 passes over the MLP's widest
    tensor (ViT at full size: 1.3 s of the encoder's 27 s). Plain ONNX ops either way."""
    from onnxscript import opset18 as op

    def translate(x, approximate: str = "none"):
        if approximate == "tanh":  # x * (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))) * 0.5
            inner = op.Mul(op.CastLike(0.7978845608028654, x), op.Add(x, op.Mul(op.CastLike(0.044715, x), op.Mul(x, op.Mul(x, x)))))
            return op.Mul(op.Mul(x, op.Add(op.Tanh(inner), op.CastLike(1.0, x))), op.CastLike(0.5, x))
        erf = op.Erf(op.Div(x, op.CastLike(1.4142135623730951, x)))
        return op.Mul(op.Mul(x, op.Add(erf, op.CastLike(1.0, x))), op.CastLike(0.5, x))

    return {torch.ops.aten.gelu.default: translate}


def translation_table() -> dict:
    """The dynamo exporter's custom translations while a graph is exported."""
    return {**_gelu_translation(), **(_mha_translation() if _export_mode["mode"] == "fused" else {})}


@contextmanager
def exporting(mode: str, chunk: int | None):
    """Inside: ``attend`` emits the ``mode`` form (see the module docstring)."""
    if mode not in ATTENTION_MODES:
        raise ClonError(f"attention: expected one of {', '.join(ATTENTION_MODES)}, got {mode!r}")
    saved = dict(_export_mode)
    _export_mode.update(mode=mode, chunk=chunk)
    try:
        yield
    finally:
        _export_mode.update(saved)


def chunked_softmax_attention(q, k, v, scaling: float, bias=None, chunk: int | None = None) -> torch.Tensor:
    """softmax(q k^T * scaling + bias) v for [B, heads, L, d] tensors, ``chunk`` query rows at a time.

    Softmax is per query row, so chunking over queries is exact; the exported graph then never holds
    more than [B, heads, chunk, Lk] scores at once. ``bias`` broadcasts over the query rows or has one
    row per query.
    """
    lq = q.shape[2]
    step = lq if not chunk or chunk >= lq else chunk
    kt = k.transpose(2, 3)
    outs = []
    for s in range(0, lq, step):
        w = torch.matmul(q[:, :, s : s + step], kt) * scaling
        if bias is not None:
            w = w + (bias[:, :, s : s + step] if bias.shape[-2] == lq and lq > 1 else bias)
        outs.append(torch.matmul(torch.softmax(w, dim=-1), v))
    return outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)


def attend_tokens(q, k, v, scaling: float) -> torch.Tensor:
    """Attention of token-major [B, L, heads, d] tensors (no bias) -> [B, Lq, heads * d]: straight into
    ``MultiHeadAttention`` when fused, no transposes."""
    b, lq, h, d = q.shape
    if _export_mode["mode"] == "fused":
        return fused_attention(q.reshape(b, lq, h * d), k.reshape(b, k.shape[1], h * d), v.reshape(b, v.shape[1], h * d),
                               h, float(scaling))
    out = attend(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), scaling)
    return out.transpose(1, 2).reshape(b, lq, h * d)


def attend(q, k, v, scaling: float, bias=None) -> torch.Tensor:
    """Attention of [B, heads, L, d] tensors -> [B, heads, Lq, d], in the form of the current export."""
    mode = _export_mode["mode"]
    if mode is None:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=scaling)
    if mode == "fused" and bias is None:
        b, h, lq, d = q.shape

        def flat(t):
            return t.transpose(1, 2).reshape(b, t.shape[2], h * d)

        out = fused_attention(flat(q), flat(k), flat(v), h, float(scaling))
        return out.view(b, lq, h, d).transpose(1, 2)
    return chunked_softmax_attention(q, k, v, scaling, bias, _export_mode["chunk"])
