"""Precompute everything the runtime needs from an onboarded set + exported graphs, and write the bundle.

Torch-free on purpose: the template descriptors and prompt embeddings are computed with the *same*
onnxruntime graphs and the *same* runtime preprocessing the robot side will use, so the stored
descriptors can never drift from what the runtime computes on proposals.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np
from tqdm import tqdm

from clon import __version__
from clon.artifacts.bundle import write_bundle
from clon.artifacts.manifest import (
    GENERIC_OBJECT_ID, SAM3_GRAPHS, TOKENIZER_MEMBER, CueRecord, DescriptorPreprocessing, DescriptorSpec, Manifest, ObjectEntry, PromptEntry,
    Sam3Preprocessing, graph_spec,
)
from clon.artifacts.object_set import ObjectSetMemory, load_object_set
from clon.errors import ClonError
from clon.artifacts import cue_weights as cues
from clon.export.quantize import precision_gate
from clon.runtime.descriptors import DescriptorExtractor
from clon.runtime.sessions import SessionOptions, make_session
from clon.runtime.text_encoder import TextEncoder, embedding_table_rows

MODEL_POINTS = 2048  # model points per object kept for S_geo (projected-box IoU needs few)


class PackError(ClonError):
    """The onboarded set and the exported graphs cannot be packed together."""


def is_colour_phrase(phrase: str) -> bool:
    """The memory's last rule: "[Dominant Color] object" (used by the colour-prompt ablations)."""
    words = phrase.strip().lower().split()
    return len(words) == 2 and words[1] == "object"


def prompt_rows(generic_prompts, memories) -> list[PromptEntry]:
    """Q = T_gen U (union of L_c), in a fixed order: generic prompts first, then each object's memory
    (``memories``: (obj_id, phrases) pairs)."""
    table = [PromptEntry(text=t, obj_id=GENERIC_OBJECT_ID) for t in generic_prompts]
    for obj_id, phrases in memories:
        for rank, phrase in enumerate(phrases):
            table.append(PromptEntry(text=phrase, obj_id=int(obj_id), rank=rank, is_colour=is_colour_phrase(phrase)))
    return table


def object_set_prompts(object_set: ObjectSetMemory) -> list[PromptEntry]:
    return prompt_rows(object_set.generic_prompts, [(o.info.obj_id, o.memory.phrases) for o in object_set.objects])


def cue_record(s_dis: float, e_app: float, g_dis: float) -> CueRecord:
    """The object-set statistics and the cue weights they fix (paper Sec. 3.3, ``artifacts/cue_weights.py``)."""
    w = cues.cue_weights(s_dis, e_app, g_dis)
    return CueRecord(s_dis=float(s_dis), e_app=float(e_app), g_dis=float(g_dis), w_sem=float(w.w_sem),
                     w_app=float(w.w_app), w_geo=float(w.w_geo), lambda_sem=cues.LAMBDA_SEM, tau_app=cues.TAU_APP)


def _resample_points(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(points) == 0:
        raise PackError("an object has no model points")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(points), size=n, replace=len(points) < n)
    return np.asarray(points, np.float32)[np.sort(idx)]


def geometry_arrays(object_set: ObjectSetMemory) -> dict[str, np.ndarray]:
    """Per-object template poses, boxes and model points for S_geo."""
    objs = object_set.objects
    n_views = {o.templates.n_views for o in objs}
    if len(n_views) != 1:
        raise PackError(f"all objects need the same number of template views, got {sorted(n_views)}")
    return {
        "template_R": np.stack([o.templates.R for o in objs]).astype(np.float64),
        "template_t_mm": np.stack([o.templates.t_mm for o in objs]).astype(np.float64),
        "model_points_mm": np.stack([_resample_points(o.model_points_mm, MODEL_POINTS, i) for i, o in enumerate(objs)]),
        "bbox_size_mm": np.stack([np.asarray(o.info.bbox_size_mm, np.float64) for o in objs]),
        "diameter_mm": np.array([o.info.diameter_mm for o in objs], np.float64),
    }


def _external_data_files(graph: Path) -> list[Path]:
    import onnx

    model = onnx.load(str(graph), load_external_data=False)
    locations: set[str] = set()
    for tensor in model.graph.initializer:
        for entry in tensor.external_data:
            if entry.key == "location":
                locations.add(entry.value)
    return [graph.parent / loc for loc in sorted(locations)]


def template_descriptors(object_set: ObjectSetMemory, extractor, patch_dtype: str) -> dict[str, np.ndarray]:
    cls, patches, valid = [], [], []
    for obj in tqdm(object_set.objects, desc="template descriptors", unit="object", leave=False):
        c, p, v = extractor.describe_templates(obj.templates)
        cls.append(c)
        patches.append(p)
        valid.append(v)
    return {
        "template_cls": np.stack(cls).astype(np.float32),
        "template_patches": np.stack(patches).astype(patch_dtype),
        "template_patch_valid": np.stack(valid).astype(np.uint8),
    }


def pack_bundle(
    object_set: str | Path | ObjectSetMemory,
    graphs: dict[str, Path],
    out_path: str | Path,
    model_info: dict,
    *,
    tokenizer: Path | None = None,
    preprocessing: dict | None = None,
    precision: str = "fp32",
    parity: dict | None = None,
    patch_dtype: str = "float16",
    session_options: SessionOptions | None = None,
    reference_descriptor: Path | None = None,
    min_cosine: float | None = None,
) -> Path:
    """Pack an onboarded set and graph files (``{"dinov3": path, "sam3_*": path, ...}``) into one bundle.

    ``dinov3`` is required (template descriptors, s_dis). The SAM 3 graphs and the tokenizer are
    required together or not at all; without them the bundle only works with an injected proposal
    source (evaluation oracle). ``reference_descriptor`` (the fp32 descriptor graph of an fp16/int8
    bundle) turns on the precision gate: the template descriptors of both graphs are compared and the
    bundle is refused below ``min_cosine`` (``precision_gate``).
    """
    osm = object_set if isinstance(object_set, ObjectSetMemory) else load_object_set(object_set)
    if not osm.objects:
        raise PackError("the object set has no objects")
    graphs = {k: Path(v) for k, v in graphs.items()}
    if "dinov3" not in graphs:
        raise PackError("pack_bundle needs a 'dinov3' descriptor graph")
    sam3 = [g for g in SAM3_GRAPHS if g in graphs]
    if sam3 and (len(sam3) != len(SAM3_GRAPHS) or tokenizer is None):
        missing = [g for g in SAM3_GRAPHS if g not in graphs] + ([] if tokenizer else ["tokenizer.json"])
        raise PackError(f"SAM 3 graphs are incomplete: missing {', '.join(missing)}")
    options = session_options or SessionOptions()
    prompts = object_set_prompts(osm)
    arrays = geometry_arrays(osm)

    extractor = DescriptorExtractor(make_session(graphs["dinov3"], options))
    arrays.update(template_descriptors(osm, extractor, patch_dtype))
    del extractor  # one graph's session in memory at a time
    gate = None
    if reference_descriptor is not None:
        ref = DescriptorExtractor(make_session(Path(reference_descriptor), options))
        gate = precision_gate(template_descriptors(osm, ref, "float32"), arrays, precision, min_cosine)
        del ref
    prototypes = arrays["template_cls"].mean(axis=1)  # g'_c = mean of the N_T class tokens
    s_dis = cues.s_dis(prototypes)

    if sam3:
        encoder = TextEncoder(make_session(graphs["sam3_text"], options), tokenizer,
                              embedding_rows=embedding_table_rows(graphs["sam3_text"]))
        features, mask = encoder.embed([p.text for p in prompts])
        arrays["prompt_features"] = features.astype(np.float32)
        arrays["prompt_mask"] = mask.astype(np.int64)

    objects = [ObjectEntry(obj_id=int(o.info.obj_id), name=o.info.name, index=i, e_app=float(o.e_app),
                           memory_source=o.memory.source) for i, o in enumerate(osm.objects)]
    return write_packed(
        out_path, graphs, tokenizer, arrays, objects, prompts, cue_record(s_dis, osm.e_app, osm.g_dis),
        model_info=model_info, preprocessing=preprocessing, precision=precision, parity=parity,
        extra_manifest={"object_set": {"metadata": osm.metadata, "clon_version": osm.clon_version, "schema": osm.schema},
                        **({"precision_gate": gate} if gate else {})},
    )


def graph_members(graphs: dict[str, Path]) -> tuple[dict[str, Path], dict]:
    """Bundle members of the graph files (each .onnx with its external-data files beside it) and the
    manifest's ``graphs`` block (with each graph's input/output signature)."""
    files: dict[str, Path] = {}
    specs = {}
    for name, path in graphs.items():
        path = Path(path)
        if not path.is_file():
            raise PackError(f"graph {name!r}: file {path} does not exist")
        member = f"models/{path.name}"
        files[member] = path
        extra = []
        for data in _external_data_files(path):
            if not data.is_file():
                raise PackError(f"graph {name!r}: external data file {data} is missing")
            files[f"models/{data.name}"] = data
            extra.append(f"models/{data.name}")
        specs[name] = graph_spec(name, member, extra)
    return files, specs


def _preprocessing(p: dict | None) -> tuple[Sam3Preprocessing, DescriptorPreprocessing]:
    """The exporter's preprocessing dicts (``sam3_preprocessing`` / ``dinov3_preprocessing``) as records."""
    p = p or {}

    def pick(cls, d):
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in cls.__dataclass_fields__})

    return pick(Sam3Preprocessing, p.get("sam3") or {}), pick(DescriptorPreprocessing, p.get("dinov3") or {})


def descriptor_spec(model_info: dict, arrays: dict[str, np.ndarray]) -> DescriptorSpec:
    """The manifest's ``descriptor`` block from the descriptor's model info (``models["descriptor"]``, or
    ``models["dinov3"]`` for callers that predate the seam) and the template descriptors' channel count."""
    info = dict(model_info.get("descriptor") or model_info.get("dinov3") or {})
    return DescriptorSpec(
        name=str(info.get("name") or "dinov3"),
        source=str(info.get("source", "?")),
        random_weights=bool(info.get("random_weights", True)),
        dim=int(arrays["template_cls"].shape[-1]),
        pool=str(info.get("pool", "class-token")),
    )


def write_packed(out_path, graphs: dict[str, Path], tokenizer: Path | None, arrays: dict[str, np.ndarray],
                 objects: list[ObjectEntry], prompts: list[PromptEntry], cue_values: CueRecord, *,
                 model_info: dict, preprocessing: dict | None, precision: str, parity: dict | None = None,
                 extra_manifest: dict | None = None) -> Path:
    """Write the manifest, graphs and arrays as one bundle: the one writer of the bundle contract."""
    files, specs = graph_members(graphs)
    if tokenizer is not None:
        files[TOKENIZER_MEMBER] = Path(tokenizer)
    sam3_prep, descriptor_prep = _preprocessing(preprocessing)
    manifest = Manifest(
        clon_version=__version__,
        created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        models=model_info,
        precision=precision,
        graphs=specs,
        objects=tuple(objects),
        prompts=tuple(prompts),
        cues=cue_values,
        sam3=sam3_prep,
        descriptor=descriptor_prep,
        descriptor_model=descriptor_spec(model_info, arrays),
        parity=parity or {},
        extra=dict(extra_manifest or {}),
    )
    return write_bundle(out_path, manifest, files, arrays)
