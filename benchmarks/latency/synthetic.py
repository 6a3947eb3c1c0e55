"""Synthetic inputs of the benchmark: the test scene, the object set and its bundle, size subsets of it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from clon.artifacts.manifest import GENERIC_OBJECT_ID, GENERIC_PROMPTS, ObjectEntry
from clon.benchmarks.latency.constants import IMAGE_HW, N_VIEWS, RANDOM_NOTE, BenchError
from clon.export.pack import cue_record, prompt_rows, write_packed
from clon.export.toy_bundle import synthetic_object_arrays
from clon.runtime.sessions import make_session
from clon.runtime.text_encoder import TextEncoder


def synthetic_scene(hw=IMAGE_HW, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb uint8 [H,W,3], depth_mm f32 [H,W], K [3,3]): coloured blobs on a table at ~700 mm."""
    rng = np.random.default_rng(seed)
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rgb = np.stack([96 + 40 * np.sin(xx / 37.0 + c) * np.cos(yy / 23.0 - c) for c in range(3)], axis=-1)
    depth = np.full((h, w), 700.0, np.float32) + 0.05 * (yy - h / 2)
    for _ in range(12):
        cy, cx = rng.uniform(0.1 * h, 0.9 * h), rng.uniform(0.1 * w, 0.9 * w)
        ry, rx = rng.uniform(0.04 * h, 0.15 * h), rng.uniform(0.04 * w, 0.12 * w)
        inside = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
        rgb[inside] = rng.uniform(20, 235, 3)
        depth[inside] -= rng.uniform(20, 80)
    rgb = np.clip(rgb + rng.normal(0, 4, rgb.shape), 0, 255).astype(np.uint8)
    f = 572.4114 * w / 640.0  # LINEMOD focal length scaled to the image width
    K = np.array([[f, 0, w / 2 - 0.5], [0, f * 573.57043 / 572.4114, h / 2 - 0.5], [0, 0, 1]], np.float64)
    return rgb, depth, K


_COLOURS = ("red", "green", "blue", "yellow", "white", "black", "grey", "orange", "brown")
_MATERIALS = ("metal", "plastic", "wooden", "shiny", "matte", "industrial")
_SHAPES = ("box", "cup", "mug", "bottle", "can", "duck", "toy", "block", "brick", "screw", "bolt", "nut", "gear",
           "clamp", "bracket", "drill", "cylinder", "sphere", "cube", "cone", "ring", "handle", "lid", "cap",
           "plate", "washer", "spring", "pin", "shaft", "bearing", "connector", "housing", "component")


def synthetic_memory(n_objects: int) -> list[tuple[str, list[str]]]:
    """(name, 4 phrases) per object, the last one "[Colour] object" like the paper's memory."""
    out = []
    for i in range(int(n_objects)):
        colour, material, shape = _COLOURS[i % 9], _MATERIALS[i % 6], _SHAPES[i % len(_SHAPES)]
        part = _SHAPES[(7 * i + 3) % len(_SHAPES)]
        out.append((f"{colour}_{shape}_{i + 1}", [f"{material} {shape}", f"{colour} {material} {shape}",
                                                   f"{shape} with {part}", f"{colour} object"]))
    return out


def synthetic_prompts(memory: list[tuple[str, list[str]]]) -> list:
    """Generic prompts first, then each object's phrases: the first C objects' prompts form a prefix."""
    return prompt_rows(GENERIC_PROMPTS, [(i + 1, phrases) for i, (_, phrases) in enumerate(memory)])


def _prompt_features(graph_text: Path, tokenizer_path: Path, texts: list[str], session_options) -> tuple[np.ndarray, np.ndarray]:
    """Prompt text features through the bundle's own text graph (runtime TextEncoder when present)."""
    return TextEncoder(make_session(graph_text, session_options), tokenizer_path).embed(texts)


def write_bench_bundle(out_path: Path, graphs: dict[str, Path], tokenizer_path: Path, n_objects: int, model_info: dict,
                       preprocessing: dict, precision: str, seed: int = 0, session_options=None) -> Path:
    """A bundle for ``n_objects`` synthetic objects over exported graphs (same manifest/arrays contract
    as ``pack_bundle``; template descriptors are random, see :func:`synthetic_object_arrays`)."""
    from clon.artifacts import cue_weights as cues

    memory = synthetic_memory(n_objects)
    prompts = synthetic_prompts(memory)
    dim = int(model_info["dinov3"]["hidden_size"])
    grid = int(preprocessing["dinov3"]["size"]) // int(preprocessing["dinov3"]["patch"])
    arrays = synthetic_object_arrays(n_objects, dim, grid * grid, seed, n_views=N_VIEWS)
    features, mask = _prompt_features(graphs["sam3_text"], tokenizer_path, [p.text for p in prompts], session_options)
    arrays["prompt_features"] = np.asarray(features, np.float32)
    arrays["prompt_mask"] = np.asarray(mask, np.int64)
    e_app = 0.1  # below tau_app: all three cues carry weight, so every scoring kernel is timed
    objects = [ObjectEntry(obj_id=i + 1, name=name, index=i) for i, (name, _) in enumerate(memory)]
    # prompts are precomputed above; the runtime needs the text graph only for new phrases
    runtime_graphs = {k: v for k, v in graphs.items() if k != "sam3_text"}
    cue_values = cue_record(cues.s_dis(arrays["template_cls"].mean(axis=1)), e_app, cues.g_dis(arrays["bbox_size_mm"]))
    return write_packed(out_path, runtime_graphs, tokenizer_path, arrays, objects, prompts, cue_values,
                        model_info=model_info, preprocessing=preprocessing,
                        precision=precision, extra_manifest={"benchmark": {"synthetic_templates": True, "note": RANDOM_NOTE}})


def subset_bundle(bundle, n_objects: int):
    """A view of ``bundle`` restricted to its first ``n_objects`` objects and their prompts.

    Graph members stay shared (same cache); the prompts kept must be a prefix of the bundle's prompt
    list so prompt ids keep indexing the full bundle's ``prompt_features`` (one proposer for all sizes).
    """
    m = bundle.manifest
    objects = m.objects
    if n_objects > len(objects):
        raise BenchError(f"{bundle.path}: asked for {n_objects} objects, the bundle has {len(objects)}")
    keep_objs = objects[:n_objects]
    ids = {o.obj_id for o in keep_objs}
    prompts = m.prompts
    sel = [i for i, p in enumerate(prompts) if p.obj_id == GENERIC_OBJECT_ID or p.obj_id in ids]
    if sel != list(range(len(sel))):
        raise BenchError(f"{bundle.path}: the prompts of the first {n_objects} objects are not a prefix of the prompt "
                         "list (generic first, then object by object); the benchmark cannot subset this bundle")
    arrays = dict(bundle.arrays)
    n_all = len(objects)
    for k, a in list(arrays.items()):
        if k.startswith("prompt_"):
            arrays[k] = a[: len(sel)]
        elif a.ndim >= 1 and a.shape[0] == n_all and not k.startswith("prompt_"):
            arrays[k] = a[:n_objects]
    manifest = dataclasses.replace(m, objects=keep_objs, prompts=tuple(prompts[i] for i in sel))
    return dataclasses.replace(bundle, manifest=manifest, _arrays=arrays)
