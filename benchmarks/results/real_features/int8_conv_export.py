"""int8 variants of the MobileNetV2 descriptor graph that `clon export --precision int8` does not offer.

The default int8 (``export/quantize.py``: dynamic, per-tensor QInt8, op types MatMul/Gemm) leaves a CNN
untouched. This script runs the SAME export pipeline (``clon.export.pipeline.export_bundle``, int8, the
ImageNet MobileNetV2, tiny random SAM 3) with only the descriptor graph (dinov3.onnx slot) quantised
differently, without changing the project code (patched in this process only):

- ``conv-pertensor``: ``convert_graph(..., int8_ops=("Conv", "MatMul", "Gemm"))``: dynamic ConvInteger,
  per-tensor QInt8 weights, all convolutions;
- ``conv-perchannel-nodw``: ``quantize_dynamic(per_channel=True, weight_type=QUInt8)`` with the depthwise
  convolutions (group > 1) in ``nodes_to_exclude``.

The precision gate runs at its default bound (0.98) and its refusal message is recorded; the bundle is then
packed anyway (bound 0, and a parity failure is recorded instead of raised) so that its S_sem drift and
ΔAP can be measured. Such a bundle is a measurement device, never a product bundle.

    python benchmarks/results/real_features/int8_conv_export.py S --variant conv-pertensor --out int8conv.clon \
        --record int8conv.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("object_set")
    ap.add_argument("--variant", choices=("conv-pertensor", "conv-perchannel-nodw"), required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--record", required=True, help="JSON: settings, refusal messages, gate record")
    args = ap.parse_args(argv)

    import onnx
    import onnxruntime.quantization as oq

    import clon.export.graphs as graphs
    import clon.export.parity as parity
    import clon.export.quantize as quantize
    from clon.export.pipeline import ExportOptions, export_bundle

    rec: dict = {"variant": args.variant, "object_set": args.object_set, "out": args.out}
    orig_convert, orig_qd = graphs.convert_graph, oq.quantize_dynamic
    orig_gate, orig_parity = quantize.precision_gate, parity.check_graphs

    def qd_perchannel(src, dst, **kw):
        m = onnx.load(str(src), load_external_data=False)
        dw = [n.name for n in m.graph.node if n.op_type == "Conv"
              and any(a.name == "group" and a.i > 1 for a in n.attribute)]
        convs = sum(n.op_type == "Conv" for n in m.graph.node)
        rec["settings"] = {"mode": "dynamic", "weight_type": "QUInt8", "per_channel": True,
                           "op_types": kw.get("op_types_to_quantize"), "convs": convs,
                           "excluded_depthwise": len(dw)}
        kw.update(per_channel=True, weight_type=oq.QuantType.QUInt8, nodes_to_exclude=dw)
        return orig_qd(src, dst, **kw)

    def convert(path, dst, precision, *a, **k):
        if Path(path).name != "dinov3.onnx" or precision != "int8":
            return orig_convert(path, dst, precision, *a, **k)
        ops = ("Conv", "MatMul", "Gemm")
        if args.variant == "conv-pertensor":
            m = onnx.load(str(path), load_external_data=False)
            rec["settings"] = {"mode": "dynamic", "weight_type": "QInt8", "per_channel": False, "op_types": list(ops),
                               "convs": sum(n.op_type == "Conv" for n in m.graph.node), "excluded_depthwise": 0}
            return orig_convert(path, dst, precision, int8_ops=ops)
        oq.quantize_dynamic = qd_perchannel
        try:
            return orig_convert(path, dst, precision, int8_ops=ops)
        finally:
            oq.quantize_dynamic = orig_qd

    def gate(reference, converted, precision, min_cosine=None):
        try:
            return orig_gate(reference, converted, precision, min_cosine)
        except quantize.PrecisionGateError as exc:
            rec["gate_refusal"] = str(exc)
            return {**orig_gate(reference, converted, precision, 0.0), "refused_at": quantize.DESCRIPTOR_MIN_COSINE[precision],
                    "packed_anyway_for_measurement": True}

    def run_par(*a, **k):
        try:
            return orig_parity(*a, **k)
        except Exception as exc:  # ParityError
            rec["parity_refusal"] = f"{type(exc).__name__}: {exc}"
            return {}

    graphs.convert_graph, quantize.precision_gate, parity.check_graphs = convert, gate, run_par
    t = time.perf_counter()
    export_bundle(args.object_set, args.out, ExportOptions(descriptor="mobilenetv2-imagenet", random="tiny",
                                                            precision="int8"))
    rec["wall_s"] = round(time.perf_counter() - t, 1)
    from clon.artifacts.bundle import read_bundle

    rec["precision_gate"] = read_bundle(args.out).raw_manifest.get("precision_gate")
    Path(args.record).write_text(json.dumps(rec, indent=1))
    print(json.dumps(rec, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
