"""Precision options for exported graphs: fp32 (as exported), fp16 (weights + compute, fp32 I/O) and
int8 dynamic quantisation of MatMul/Gemm weights (CPU; ~4x smaller, faster on ViT-style graphs)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from clon.artifacts.manifest import PRECISIONS
from clon.errors import ClonError

# Parity tolerance (relative to each output's range) used for each precision when the caller asks for
# the fp32 default: fp16/int8 cannot reach 1e-4, so their bound is the precision's own.
PRECISION_TOLERANCE = {"fp32": 1e-4, "fp16": 2e-2, "int8": 0.25}
_BIG = 1 << 30
# Precision gate: the lowest cosine to fp32 a template class descriptor may have in a reduced-precision
# bundle. S_sem is a cosine of these descriptors (paper Sec. 3.2), so a drift of 1 - c moves S_sem by up
# to about that much; 0.98 keeps it below the typical gap between the best and second-best object.
DESCRIPTOR_MIN_COSINE = {"fp16": 0.995, "int8": 0.98}  # fp16 of the ImageNet MobileNetV2: 0.9985 min measured


class PrecisionError(ClonError):
    """An unknown precision or a graph that cannot be converted to it."""


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise PrecisionError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


def _data_bytes(path: Path) -> int:
    data = path.with_name(path.name + ".data")
    return path.stat().st_size + (data.stat().st_size if data.exists() else 0)


def _outputs_not_initializers(model):
    """Constant outputs (e.g. the shape-only position encoding) come straight from an initializer; the
    fp16 converter would then define the name twice. Route them through an Identity node."""
    import onnx

    outs = {o.name for o in model.graph.output}
    for init in model.graph.initializer:
        if init.name in outs:
            const = init.name + "__const"
            model.graph.node.append(onnx.helper.make_node("Identity", [const], [init.name]))
            init.name = const
    return model


INT8_OPS = ("MatMul", "Gemm")


def convert_graph(src: Path, dst: Path, precision: str, int8_ops: tuple[str, ...] = INT8_OPS) -> Path:
    """Write ``src`` converted to ``precision`` at ``dst`` (atomically); fp32 is a no-op returning ``src``.

    int8: dynamic quantisation of the ``int8_ops`` weights (per tensor). "Conv" is not in the default:
    dynamic ConvInteger on MobileNetV2 drops its descriptor cosine to fp32 to ~0.44 (measured on the
    ImageNet weights), which the precision gate (``precision_gate``) refuses."""
    import onnx

    check_precision(precision)
    src, dst = Path(src), Path(dst)
    if precision == "fp32":
        return src
    external = _data_bytes(src) > _BIG
    stage = dst.parent / f".{dst.name}.staging"  # final file names inside, so external-data links stay valid
    stage.mkdir(parents=True, exist_ok=True)
    tmp = stage / dst.name
    try:
        if precision == "fp16":
            from onnxruntime.transformers.float16 import convert_float_to_float16

            model = _outputs_not_initializers(onnx.load(str(src)))
            # keep_io_types: callers feed and read fp32; Resize/range ops stay fp32 (ORT CPU lacks fp16 kernels)
            model16 = convert_float_to_float16(model, keep_io_types=True, disable_shape_infer=True,
                                               op_block_list=["Resize", "Range", "RandomNormalLike"])
            onnx.save(model16, str(tmp), save_as_external_data=external, location=dst.name + ".data")
        else:
            from onnxruntime.quantization import QuantType, quantize_dynamic

            quantize_dynamic(str(src), str(tmp), weight_type=QuantType.QInt8, op_types_to_quantize=list(int8_ops),
                             use_external_data_format=external)
    except PrecisionError:
        raise
    except Exception as exc:
        shutil.rmtree(stage, ignore_errors=True)
        raise PrecisionError(f"{src.name}: conversion to {precision} failed ({type(exc).__name__}: {exc})") from exc
    # keep the clon.* metadata of the source (preprocessing constants) on the converted graph
    m_src = onnx.load(str(src), load_external_data=False)
    m_dst = onnx.load(str(tmp), load_external_data=False)
    have = {p.key for p in m_dst.metadata_props}
    for p in m_src.metadata_props:
        if p.key not in have:
            m_dst.metadata_props.add(key=p.key, value=p.value)
    m_dst.metadata_props.add(key="clon.precision", value=precision)
    onnx.save(m_dst, str(tmp))
    for f in sorted(stage.iterdir(), key=lambda f: f.suffix == ".onnx"):  # data first, graph last
        f.replace(dst.parent / f.name)
    stage.rmdir()
    return dst


class PrecisionGateError(PrecisionError):
    """A reduced-precision descriptor graph whose template descriptors drift too far from fp32."""


def _row_cosines(a, b):
    a = np.asarray(a, np.float64).reshape(-1, np.shape(a)[-1])
    b = np.asarray(b, np.float64).reshape(-1, np.shape(b)[-1])
    den = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return np.divide((a * b).sum(axis=1), den, out=np.zeros(len(a)), where=den > 0)


def precision_gate(reference: dict, converted: dict, precision: str, min_cosine: float | None = None) -> dict:
    """Cosine of each template's class descriptor (and of its valid patch descriptors) to fp32;
    raises ``PrecisionGateError`` when the lowest class cosine is below the bound. Returns the record
    kept in the manifest (``precision_gate``)."""
    check_precision(precision)
    bound = float(DESCRIPTOR_MIN_COSINE.get(precision, 1.0) if min_cosine is None else min_cosine)
    cls = _row_cosines(reference["template_cls"], converted["template_cls"])
    valid = np.asarray(reference["template_patch_valid"], bool).reshape(-1)
    patch = _row_cosines(reference["template_patches"], converted["template_patches"])[valid]
    rec = {"precision": precision, "bound": bound, "cls_min": float(cls.min()), "cls_median": float(np.median(cls)),
           "patch_min": float(patch.min()) if patch.size else 1.0,
           "patch_median": float(np.median(patch)) if patch.size else 1.0, "templates": int(cls.size)}
    if rec["cls_min"] < bound:
        raise PrecisionGateError(f"{precision} descriptor graph: template descriptor cosine to fp32 {rec['cls_min']:.4f} "
                                 f"(median {rec['cls_median']:.4f}) is below the bound {bound:g}; export at a higher "
                                 "precision, or lower --min-cosine knowingly")
    return rec
