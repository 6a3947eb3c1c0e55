"""OpenVINO behind the session interface, and the gate that compares it with onnxruntime fp32 graph by graph."""

from __future__ import annotations

import numpy as np
import pytest

from clon.runtime.engine_check import agreement, check_engine, kept_agreement, report_lines
from clon.runtime.sessions import SessionOptions, make_session

ov = pytest.importorskip("openvino", reason="the 'openvino' extra (pip install openvino) is not installed")


@pytest.fixture(scope="module")
def tiny_bundle(tiny_models, tiny_export, tmp_path_factory):
    from clon.artifacts.bundle import read_bundle
    from clon.benchmarks.latency.synthetic import write_bench_bundle
    from clon.export.graphs import preprocessing_metadata

    sam3, dino = tiny_models
    path = write_bench_bundle(tmp_path_factory.mktemp("ov") / "b.clon", tiny_export.graphs, tiny_export.tokenizer, 2,
                              {"sam3": sam3.info, "dinov3": dino.info}, preprocessing_metadata(sam3, dino), "fp32")
    return read_bundle(path)


def test_openvino_session_has_the_onnxruntime_interface_and_its_numbers(tiny_export):
    path = tiny_export.graphs["sam3_vision"]
    ref = make_session(path, SessionOptions(threads=2))
    s = make_session(path, SessionOptions(threads=2, engine="openvino", compute="fp32"))
    assert [i.name for i in s.get_inputs()] == [i.name for i in ref.get_inputs()]
    assert [o.name for o in s.get_outputs()] == [o.name for o in ref.get_outputs()]
    assert s.get_modelmeta().custom_metadata_map == ref.get_modelmeta().custom_metadata_map
    assert s.get_providers() == ["OpenVINO-CPU-f32"]
    x = {"pixel_values": np.random.default_rng(0).uniform(-1, 1, (1, 3, 112, 112)).astype(np.float32)}
    first = s.run(None, x)
    for a, b in zip(first, ref.run(None, x)):
        assert agreement(b, a)["err_of_range"] < 1e-4
    second = s.run(["pos_2", "fpn_0"], {"pixel_values": x["pixel_values"] * 0.5})
    assert not np.array_equal(second[1], first[0])  # outputs are copies, not the request's reused buffers
    with pytest.raises(Exception, match="missing inputs"):
        s.run(None, {})


def test_bundle_session_runs_on_openvino_and_the_gate_passes(tiny_bundle):
    report = check_engine(tiny_bundle, SessionOptions(threads=2, engine="openvino", compute="auto"), threshold=0.4)
    assert [r["graph"] for r in report["graphs"]] == ["sam3_vision", "sam3_decoder", "sam3_mask", "dinov3"]
    assert report["ok"], report_lines(report)
    assert report["provider"].startswith("OpenVINO-CPU-")
    dec = report["graphs"][1]
    assert set(dec["outputs"]) >= {"pred_logits", "presence_logits", "pred_boxes"} and "kept" in dec
    assert "gate passed" in report_lines(report)[-1]


@pytest.mark.parametrize("compute", ["fp32", "auto"])  # auto: bf16 on AMX CPUs, what `clon bundle check-engine` runs
def test_gate_on_random_weights_warns_and_never_passes_an_empty_comparison(tiny_bundle, compute):
    """Random SAM 3 scores never reach 0.5: the kept-query check at 0.5 compares nothing and says so, and
    the verdict rests on the calibrated comparison, with a random-weights warning on top."""
    report = check_engine(tiny_bundle, SessionOptions(threads=2, engine="openvino", compute=compute), threshold=0.5)
    lines = report_lines(report)
    dec = report["graphs"][1]
    assert report["random_weights"] and lines[0].startswith("WARNING: this bundle was built from RANDOM weights")
    assert not dec["kept"]["compared"] and dec["kept"]["kept_fp32"] == dec["kept"]["kept"] == 0
    assert dec["kept"]["calibrated"]["compared"] and dec["kept"]["calibrated"]["kept_fp32"] > 0
    assert "not compared: 0 kept queries on both sides" in "\n".join(lines)
    assert report["verdict"] == "passed" and lines[-1].startswith("gate passed (kept queries compared at the calibrated")


def test_agreement_and_kept_check_catch_real_differences():
    a = np.linspace(-1, 1, 100)
    same = agreement(a, a)
    assert same["cosine"] == pytest.approx(1.0) and same["err_of_range"] == 0.0
    assert agreement(a, a + 0.2)["err_of_range"] == pytest.approx(0.1)
    assert agreement(np.zeros(3), np.zeros(3))["cosine"] == 1.0  # a constant output is not a division by zero
    ref = np.array([[0.10, 0.49, 0.80]])
    assert kept_agreement(ref, ref + [[0, 0.02, 0]], 0.5)["ok"]  # 0.49 -> 0.51 sits within tolerance
    bad = kept_agreement(ref, np.array([[0.10, 0.49, 0.30]]), 0.5)
    assert not bad["ok"] and bad["flipped_beyond_tolerance"] == 1 and bad["kept"] == 0


def test_metadata_reader_matches_onnx_and_refuses_broken_files(tiny_export, tmp_path):
    import onnx

    from clon.runtime.openvino_engine import EngineError, onnx_metadata

    for path in tiny_export.graphs.values():
        want = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
        assert onnx_metadata(path) == want and want
    for name, data in (("empty.onnx", b""), ("cut.onnx", b"\x08"), ("short.onnx", b"\x3a\x05ab")):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(EngineError, match="empty|truncated|malformed"):
            onnx_metadata(tmp_path / name)


def test_bad_engine_values_are_named_errors():
    from clon.errors import ClonError

    with pytest.raises(ClonError, match="engine: expected one of onnxruntime, openvino, got 'tvm'"):
        SessionOptions(engine="tvm")
    with pytest.raises(ClonError, match="compute 'bf16' needs engine 'openvino'"):
        SessionOptions(compute="bf16")
    with pytest.raises(ClonError, match="runs graph files"):
        make_session(b"\x08\x07", SessionOptions(engine="openvino"))
