"""Weight-free bundles: a toy DINOv3-shaped descriptor graph, toy bundles packed through the exporter's one
writer, and random template arrays of the real shapes. The MuJoCo pick packs its rendered templates with
``toy_bundle`` when it runs without SAM 3 (``robot.sim.runtime``); the tests and the latency and server load
benchmarks use the rest, so this sits below robot and benchmarks.

The graph has the ``dinov3`` contract (``pixel_values`` [B,3,224,224] -> ``cls_token`` [B,D],
``patch_tokens`` [B,196,D]) built from a fixed random 16 x 16 patch embedding + tanh, so it is
deterministic, fast (~1 ms per crop) and colour/texture sensitive — enough to tell objects apart in
end-to-end tests. ``onnx`` is imported only inside (it is not needed to *run* a bundle).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from clon.artifacts.manifest import IMAGENET_MEAN, IMAGENET_STD, CueRecord, ObjectEntry, PromptEntry
from clon.artifacts.object_set import (N_TEMPLATES, LinguisticMemory, ObjectInfo, ObjectSetMemory, OnboardedObject,
                                       Templates)
from clon.export.pack import cue_record, write_packed
from clon.runtime.descriptors import DescriptorExtractor
from clon.runtime.sessions import make_session


def toy_dinov3_graph(path: str | os.PathLike, dim: int = 32, size: int = 224, patch: int = 16, seed: int = 0) -> Path:
    """Write the toy descriptor graph to ``path`` and return it."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    g = size // patch
    w = (rng.standard_normal((dim, 3, patch, patch)) / np.sqrt(3 * patch * patch)).astype(np.float32)
    b = (0.1 * rng.standard_normal(dim)).astype(np.float32)
    nodes = [
        helper.make_node("Conv", ["pixel_values", "W", "B"], ["conv"], kernel_shape=[patch, patch], strides=[patch, patch]),
        helper.make_node("Tanh", ["conv"], ["act"]),
        helper.make_node("Reshape", ["act", "shape"], ["flat"]),
        helper.make_node("Transpose", ["flat"], ["patch_tokens"], perm=[0, 2, 1]),
        helper.make_node("ReduceMean", ["patch_tokens", "axes"], ["cls_token"], keepdims=0),
    ]
    graph = helper.make_graph(
        nodes,
        "toy_dinov3",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["B", 3, size, size])],
        [
            helper.make_tensor_value_info("cls_token", TensorProto.FLOAT, ["B", dim]),
            helper.make_tensor_value_info("patch_tokens", TensorProto.FLOAT, ["B", g * g, dim]),
        ],
        [
            numpy_helper.from_array(w, "W"),
            numpy_helper.from_array(b, "B"),
            numpy_helper.from_array(np.array([0, dim, g * g], np.int64), "shape"),
            numpy_helper.from_array(np.array([1], np.int64), "axes"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    prep = {"size": size, "patch": patch, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD), "resize": "bilinear-antialias"}
    for k, v in {"clon.graph": "dinov3", "clon.preprocessing": json.dumps(prep), "clon.toy": "true"}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def toy_bundle(
    out_path: str | os.PathLike,
    templates: list,
    names: list[str],
    obj_ids: list[int],
    model_points_mm: np.ndarray,
    weights: tuple[float, float, float] = (0.6, 0.2, 0.2),
    prompts: list | None = None,
    work_dir: str | os.PathLike | None = None,
    dim: int = 32,
) -> Path:
    """Pack a bundle from per-object ``Templates`` (rgb, mask, R, t_mm) with the toy descriptor graph,
    through the exporter's one bundle writer (``write_packed``).

    No SAM 3 graphs: run it with a ``proposal_source``. The manifest says the weights are random.
    """
    work = Path(work_dir or tempfile.mkdtemp(prefix="clon-toy-"))
    graph = toy_dinov3_graph(work / "dinov3.onnx", dim=dim)
    ext = DescriptorExtractor(make_session(graph))
    cls, patches, valid = zip(*(ext.describe_templates(t) for t in templates))
    if prompts is None:
        prompts = [PromptEntry("object")] + [PromptEntry(name, oid, 0) for oid, name in zip(obj_ids, names)]
    points = np.asarray(model_points_mm, np.float64)
    arrays = {
        "template_cls": np.stack(cls).astype(np.float32),
        "template_patches": np.stack(patches).astype(np.float16),
        "template_patch_valid": np.stack(valid).astype(np.uint8),
        "template_R": np.stack([t.R for t in templates]).astype(np.float64),
        "template_t_mm": np.stack([t.t_mm for t in templates]).astype(np.float64),
        "model_points_mm": points.astype(np.float32),
        "bbox_size_mm": np.ptp(points, axis=1),
        "diameter_mm": np.ptp(points, axis=1).max(axis=1),
    }
    w_sem, w_app, w_geo = weights
    cue_values = CueRecord(s_dis=0.5, e_app=0.2, g_dis=0.5, w_sem=w_sem, w_app=w_app, w_geo=w_geo, lambda_sem=3.0, tau_app=0.25)
    objects = [ObjectEntry(obj_id=int(o), name=n, index=i) for i, (o, n) in enumerate(zip(obj_ids, names))]
    return write_packed(out_path, {"dinov3": graph}, None, arrays, objects, prompts, cue_values,
                        model_info={"dinov3": {"source": "toy", "random_weights": True}}, preprocessing=None,
                        precision="fp32")


def _random_rotations(n: int, rng) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def synthetic_object_arrays(n_objects: int, dim: int, n_patches: int, seed: int = 0, n_views: int = N_TEMPLATES,
                            n_points: int = 2048) -> dict[str, np.ndarray]:
    """Template descriptors, poses and geometry of the right shapes and dtypes (random values).

    The benchmark does not render and describe 42 templates per object (33 x 42 ViT-L passes would
    take longer than the benchmark): scoring cost depends only on these shapes, not on the values.
    """
    rng = np.random.default_rng(seed)
    c, v = int(n_objects), int(n_views)
    sizes = rng.uniform(30, 180, (c, 3))
    pts = (rng.uniform(-0.5, 0.5, (c, n_points, 3)) * sizes[:, None, :]).astype(np.float32)
    return {
        "template_cls": rng.normal(size=(c, v, dim)).astype(np.float32),
        "template_patches": rng.normal(size=(c, v, n_patches, dim)).astype(np.float16),
        "template_patch_valid": (rng.uniform(size=(c, v, n_patches)) < 0.6).astype(np.uint8),
        "template_R": _random_rotations(c * v, rng).reshape(c, v, 3, 3),
        "template_t_mm": np.tile(np.array([0.0, 0.0, 400.0]), (c, v, 1)),
        "model_points_mm": pts,
        "bbox_size_mm": sizes,
        "diameter_mm": np.linalg.norm(sizes, axis=1),
    }


def minimal_bundle(out_path: str | os.PathLike, n_objects: int = 2, extra_manifest: dict | None = None,
                   work_dir: str | os.PathLike | None = None) -> Path:
    """The smallest bundle the reader accepts: the toy descriptor graph (32-px crops, 2 x 2 patches) and
    synthetic template arrays for ``n_objects`` objects (no SAM 3); ``extra_manifest`` is stored as is."""
    work = Path(work_dir or tempfile.mkdtemp(prefix="clon-toy-"))
    graph = toy_dinov3_graph(work / "dinov3.onnx", dim=8, size=32)
    arrays = synthetic_object_arrays(n_objects, dim=8, n_patches=4, n_views=2, n_points=5)
    objects = [ObjectEntry(obj_id=i + 1, name=f"object_{i + 1}", index=i) for i in range(n_objects)]
    return write_packed(out_path, {"dinov3": graph}, None, arrays, objects, [PromptEntry("object")],
                        cue_record(0.5, 0.1, 0.5), model_info={"dinov3": {"source": "toy", "random_weights": True}},
                        preprocessing={"dinov3": {"size": 32, "patch": 16}}, precision="fp32",
                        extra_manifest=extra_manifest)


def toy_object_set(n_objects: int = 2, views: int = 3):
    """A small onboarded set in memory: flat-coloured rectangles as templates (descriptor tests)."""
    rng = np.random.default_rng(0)
    objs = []
    for i in range(n_objects):
        rgb = np.zeros((views, 64, 64, 3), np.uint8)
        mask = np.zeros((views, 64, 64), bool)
        for v in range(views):
            mask[v, 8 + v : 50, 10 : 56 - v] = True
            rgb[v][mask[v]] = rng.integers(0, 255, 3) if i else (200, 40, 40)
        R = np.repeat(np.eye(3)[None], views, 0)
        t = np.tile([0.0, 0.0, 500.0], (views, 1))
        tpl = Templates(rgb, np.where(mask, 500.0, 0).astype(np.float32), mask, R, t, np.eye(3) * 100)
        info = ObjectInfo(i + 1, f"obj{i + 1}", 50.0, np.full(3, -20.0), np.full(3, 40.0 + 10 * i))
        objs.append(OnboardedObject(info, tpl, LinguisticMemory([f"object {i + 1}"], "json:test"),
                                    rng.standard_normal((64, 3)).astype(np.float32) * 20, 0.3))
    return ObjectSetMemory(objs, e_app=0.3, g_dis=0.5)
