"""The exported attention: fused MultiHeadAttention by default, chunked standard ops on request, same numbers."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from clon.export.attention import attend, chunked_softmax_attention, exporting, fused_attention


def _qkv(b=2, h=4, lq=10, lk=12, d=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, h, lq, d, generator=g), torch.randn(b, h, lk, d, generator=g),
            torch.randn(b, h, lk, d, generator=g))


def _op_types(path) -> set[tuple[str, str]]:
    return {(n.domain, n.op_type) for n in onnx.load(str(path), load_external_data=False).graph.node}


def test_every_form_of_attend_computes_the_same_attention():
    q, k, v = _qkv()
    bias = torch.zeros(2, 1, 1, 12).masked_fill(torch.arange(12) >= 9, torch.finfo(torch.float32).min)
    ref = torch.softmax(q @ k.transpose(2, 3) * 0.3 + bias, -1) @ v
    np.testing.assert_allclose(attend(q, k, v, 0.3, bias), ref, atol=1e-5)  # torch paths: sdpa
    np.testing.assert_allclose(chunked_softmax_attention(q, k, v, 0.3, bias, chunk=3), ref, atol=1e-5)
    ref_nobias = torch.softmax(q @ k.transpose(2, 3) * 0.3, -1) @ v
    with exporting("fused", None):
        np.testing.assert_allclose(attend(q, k, v, 0.3), ref_nobias, atol=1e-5)
        np.testing.assert_allclose(attend(q, k, v, 0.3, bias), ref, atol=1e-5)  # a bias stays chunked
    with exporting("chunked", 4):
        np.testing.assert_allclose(attend(q, k, v, 0.3), ref_nobias, atol=1e-5)
    flat = [t.transpose(1, 2).reshape(2, t.shape[2], 32) for t in (q, k, v)]
    out = fused_attention(*flat, 4, 0.3).view(2, 10, 4, 8).transpose(1, 2)
    np.testing.assert_allclose(out, ref_nobias, atol=1e-5)


def test_unknown_attention_mode_is_a_named_error():
    from clon.errors import ClonError

    with pytest.raises(ClonError, match="attention: expected one of fused, chunked, got 'flash'"):
        with exporting("flash", None):
            pass


def test_fused_export_uses_multihead_attention_and_chunked_matches_it(tiny_models, tiny_export, tmp_path):
    import onnxruntime as ort

    from clon.export.sam3_onnx import VISION_OUTPUTS, Sam3VisionGraph, example_inputs, export_graph, vision_attention

    mha = ("com.microsoft", "MultiHeadAttention")
    assert mha in _op_types(tiny_export.graphs["sam3_vision"])  # the default export: ViT attention fused
    assert mha in _op_types(tiny_export.graphs["sam3_decoder"])  # and the DETR encoder's self-attention
    sam3, _ = tiny_models
    x = example_inputs(sam3.model)["pixel_values"]
    with exporting("chunked", 16), vision_attention(sam3.model):
        chunked = export_graph(Sam3VisionGraph(sam3.model).eval(), [x], tmp_path / "vision.onnx", ("pixel_values",),
                               VISION_OUTPUTS, None, {})
    assert mha not in _op_types(chunked) and ("", "Softmax") in _op_types(chunked)
    feed = {"pixel_values": x.numpy()}
    fused_out = ort.InferenceSession(str(tiny_export.graphs["sam3_vision"]), providers=["CPUExecutionProvider"]).run(None, feed)
    chunked_out = ort.InferenceSession(str(chunked), providers=["CPUExecutionProvider"]).run(None, feed)
    for a, b in zip(fused_out, chunked_out):
        assert np.abs(a - b).max() <= 1e-5 * max(1.0, float(np.ptp(b)))


def test_token_major_vit_attention_equals_the_stock_forward(tiny_models):
    from clon.export.sam3_onnx import Sam3VisionGraph, example_inputs, vision_attention

    sam3, _ = tiny_models
    x = example_inputs(sam3.model)["pixel_values"]
    graph = Sam3VisionGraph(sam3.model).eval()
    with torch.no_grad():
        stock = graph(x)
        with vision_attention(sam3.model):
            lean = graph(x)
            with exporting("fused", None):  # the fused op's torch body: sdpa on the same tokens
                fused = graph(x)
        again = graph(x)  # the context put the stock forward back
    for a, b, c, d in zip(stock, lean, fused, again):
        np.testing.assert_allclose(b, a, atol=1e-5)
        np.testing.assert_allclose(c, a, atol=1e-5)
        np.testing.assert_array_equal(d, a)


@pytest.mark.parametrize("approximate", ["none", "tanh"])
def test_exported_gelu_is_fused_by_onnxruntime_and_exact(tmp_path, approximate):
    import onnxruntime as ort

    from clon.export.sam3_onnx import export_graph

    lin = torch.nn.Sequential(torch.nn.Linear(8, 32), torch.nn.GELU(approximate=approximate)).eval()
    x = torch.randn(4, 8)
    with exporting("fused", None):
        path = export_graph(lin, [x], tmp_path / "gelu.onnx", ("x",), ("y",), None, {})
    so = ort.SessionOptions()
    so.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    (y,) = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})
    np.testing.assert_allclose(y, lin(x).detach().numpy(), atol=1e-6)
    if approximate == "none":  # onnxruntime's GeluFusion matched the exported pattern: one kernel, no Erf
        ops = {op for _, op in _op_types(tmp_path / "optimized.onnx")}
        assert "Gelu" in ops and "Erf" not in ops, ops
