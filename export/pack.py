"""Precompute everything the runtime needs from an onboarded set + exported graphs, and write the bundle.

Torch-free on purpose: the template descriptors and prompt embeddings are computed with the *same*
onnxruntime graphs and the *same* runtime preprocessing the robot side will use, so the stored
descriptors can never drift from what the runtime computes on proposals.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from clon import __version__
from clon.artifacts.bundle import MemberCopy, write_bundle
from clon.artifacts.manifest import (
    GENERIC_OBJECT_ID, SALIENCY_GRAPH, SAM3_GRAPHS, TOKENIZER_MEMBER, CueRecord, DescriptorPreprocessing, DescriptorSpec, GraphSpec,
    Manifest, ObjectEntry, PromptEntry, SaliencyPreprocessing, Sam3Preprocessing, graph_spec,
)
from clon.artifacts.object_set import ObjectSetMemory, load_object_set
from clon.display import printable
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


# Per-object rows of ``arrays.safetensors`` (axis 0 = the object), and per-prompt rows
OBJECT_ARRAYS = ("template_cls", "template_patches", "template_patch_valid", "template_R", "template_t_mm",
                 "model_points_mm", "bbox_size_mm", "diameter_mm")
PROMPT_ARRAYS = ("prompt_features", "prompt_mask")


@dataclass
class ObjectRows:
    """Everything a bundle holds about one object: its entry, its phrases and its rows of every
    object-dependent array (``OBJECT_ARRAYS``, and its phrases' ``PROMPT_ARRAYS`` rows when the bundle has
    SAM 3). A fresh pack and a bundle edit both build these and go through :func:`assemble`."""

    obj_id: int
    name: str
    e_app: float
    memory_source: str | None
    phrases: tuple[str, ...]
    arrays: dict[str, np.ndarray]


def object_rows(obj, extractor, encoder, patch_dtype: str) -> ObjectRows:
    """One onboarded object through the descriptor graph (its templates) and the text graph (its phrases)."""
    c, p, v = extractor.describe_templates(obj.templates)
    arrays = {
        "template_cls": np.asarray(c, np.float32), "template_patches": np.asarray(p).astype(patch_dtype),
        "template_patch_valid": np.asarray(v).astype(np.uint8),
        "template_R": np.asarray(obj.templates.R, np.float64), "template_t_mm": np.asarray(obj.templates.t_mm, np.float64),
        # seeded by the object's id, so the same object gets the same points in any set
        "model_points_mm": _resample_points(obj.model_points_mm, MODEL_POINTS, int(obj.info.obj_id)),
        "bbox_size_mm": np.asarray(obj.info.bbox_size_mm, np.float64), "diameter_mm": np.float64(obj.info.diameter_mm),
    }
    if encoder is not None:
        arrays.update(prompt_arrays(encoder, obj.memory.phrases))
    return ObjectRows(int(obj.info.obj_id), obj.info.name, float(obj.e_app), obj.memory.source,
                      tuple(obj.memory.phrases), arrays)


def text_encoder(graph: Path, tokenizer, options: SessionOptions) -> TextEncoder:
    return TextEncoder(make_session(graph, options), tokenizer, embedding_rows=embedding_table_rows(graph))


def describe_objects(objects, descriptor_graph: Path, text_graph: Path | None, tokenizer, patch_dtype: str,
                     options: SessionOptions, generic_prompts=None) -> tuple[list[ObjectRows], dict | None]:
    """``object_rows`` of every object (and the rows of ``generic_prompts`` when given): all templates through
    the descriptor graph, then all phrases through the text graph, one graph's session in memory at a time
    (full size: ViT-L and SAM 3's text encoder)."""
    extractor = DescriptorExtractor(make_session(Path(descriptor_graph), options))
    rows = [object_rows(o, extractor, None, patch_dtype)
            for o in tqdm(objects, desc="template descriptors", unit="object", leave=False)]
    del extractor
    generic = None
    if text_graph is not None:
        encoder = text_encoder(Path(text_graph), tokenizer, options)
        generic = prompt_arrays(encoder, generic_prompts) if generic_prompts is not None else None
        for r in rows:
            r.arrays.update(prompt_arrays(encoder, r.phrases))
    return rows, generic


def prompt_arrays(encoder, phrases) -> dict[str, np.ndarray]:
    """``phrases`` through the text graph: SAM 3 text features and their token masks."""
    features, mask = encoder.embed(list(phrases))
    return {"prompt_features": features.astype(np.float32), "prompt_mask": mask.astype(np.int64)}


def set_cues(rows: list[ObjectRows], template_cls: np.ndarray) -> CueRecord:
    """The object-set statistics from the objects alone (paper Sec. 3.3): s_dis over the class-token
    prototypes g'_c (mean of the N_T class tokens), e_app the mean of the objects' e_app (every object
    has the same N_T views, so this is the mean over all views, as onboarding computes it), g_dis over
    their centre-aligned boxes; a property of the whole set, recomputed whenever an object changes."""
    missing = [r.name for r in rows if r.e_app is None or not np.isfinite(r.e_app)]
    if missing:
        raise PackError(f"object {printable(missing[0])!r} has no e_app (its object.json predates it): re-onboard it")
    return cue_record(cues.s_dis(template_cls.mean(axis=1)), float(np.mean([r.e_app for r in rows])),
                      cues.g_dis(np.stack([r.arrays["bbox_size_mm"] for r in rows])))


@dataclass
class Packed:
    arrays: dict[str, np.ndarray]
    objects: list[ObjectEntry]
    prompts: list[PromptEntry]
    cues: CueRecord


def assemble(generic_prompts, generic_arrays: dict[str, np.ndarray] | None, rows: list[ObjectRows]) -> Packed:
    """The bundle's arrays, objects, prompts and cue record from the generic prompts' rows and each object's
    rows, in the given object order (the one step after the graphs of a fresh pack and of a bundle edit)."""
    if not rows:
        raise PackError("the object set has no objects")
    n_views = {r.arrays["template_cls"].shape[0] for r in rows}
    if len(n_views) != 1:
        raise PackError(f"all objects need the same number of template views, got {sorted(n_views)}")
    arrays = {k: np.stack([r.arrays[k] for r in rows]) for k in OBJECT_ARRAYS}
    if generic_arrays is not None:
        for k in PROMPT_ARRAYS:
            arrays[k] = np.concatenate([generic_arrays[k], *(r.arrays[k] for r in rows)])
    prompts = prompt_rows(generic_prompts, [(r.obj_id, r.phrases) for r in rows])
    objects = [ObjectEntry(obj_id=r.obj_id, name=r.name, index=i, e_app=r.e_app, memory_source=r.memory_source)
               for i, r in enumerate(rows)]
    return Packed(arrays, objects, prompts, set_cues(rows, arrays["template_cls"]))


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
    identities: dict[str, dict] | None = None,
    extra_manifest: dict | None = None,
    external_data: dict[str, list[Path]] | None = None,
) -> Path:
    """Pack an onboarded set and graph files (``{"dinov3": path, "sam3_*": path, ...}``) into one bundle.

    ``dinov3`` is required (template descriptors, s_dis). The SAM 3 graphs and the tokenizer are
    required together or not at all; without them the bundle only works with an injected proposal
    source (evaluation oracle). ``reference_descriptor`` (the fp32 descriptor graph of an fp16/int8
    bundle) turns on the precision gate: the template descriptors of both graphs are compared and the
    bundle is refused below ``min_cosine`` (``precision_gate``). ``identities`` ({graph: identity},
    ``export/graph_identity.py``) go into the manifest beside each graph.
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
    geometry_arrays(osm)  # the set's own checks (same views, model points) before any graph runs
    rows, generic = describe_objects(osm.objects, graphs["dinov3"], graphs.get("sam3_text") if sam3 else None,
                                     tokenizer, patch_dtype, options, generic_prompts=osm.generic_prompts)
    packed = assemble(osm.generic_prompts, generic, rows)
    gate = None
    if reference_descriptor is not None:
        ref = DescriptorExtractor(make_session(Path(reference_descriptor), options))
        gate = precision_gate(template_descriptors(osm, ref, "float32"), packed.arrays, precision, min_cosine)
        del ref
    return write_packed(
        out_path, graphs, tokenizer, packed.arrays, packed.objects, packed.prompts, packed.cues,
        model_info=model_info, preprocessing=preprocessing, precision=precision, parity=parity,
        extra_manifest={"object_set": {"metadata": osm.metadata, "clon_version": osm.clon_version, "schema": osm.schema},
                        **({"precision_gate": gate} if gate else {}), **(extra_manifest or {})},
        identities=identities, external_data=external_data,
    )


@dataclass(frozen=True)
class KeptGraph:
    """A graph carried over from another bundle as it is: its manifest spec (signature, identity, external data)
    and its members' sources, so writing it needs no onnx package and no re-export."""

    spec: GraphSpec
    files: dict[str, Path | MemberCopy]


def graph_members(graphs: dict[str, Path | KeptGraph], identities: dict[str, dict] | None = None,
                  external_data: dict[str, list[Path]] | None = None) -> tuple[dict[str, Path | MemberCopy], dict]:
    """Bundle members of the graph files (each .onnx with its external-data files beside it, or a ``KeptGraph``)
    and the manifest's ``graphs`` block (with each graph's input/output signature). ``external_data`` names a
    graph's data files where they are known already (an earlier bundle's manifest), so that path needs
    no onnx package."""
    files: dict[str, Path | MemberCopy] = {}
    specs = {}
    for name, path in graphs.items():
        if isinstance(path, KeptGraph):
            files.update(path.files)
            specs[name] = path.spec
            continue
        path = Path(path)
        if not path.is_file():
            raise PackError(f"graph {name!r}: file {path} does not exist")
        member = f"models/{path.name}"
        files[member] = path
        extra = []
        known = (external_data or {}).get(name)
        for data in (known if known is not None else _external_data_files(path)):
            data = Path(data)
            if not data.is_file():
                raise PackError(f"graph {name!r}: external data file {data} is missing")
            files[f"models/{data.name}"] = data
            extra.append(f"models/{data.name}")
        specs[name] = graph_spec(name, member, extra, (identities or {}).get(name))
    return files, specs


def _pick(cls, d: dict):
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in cls.__dataclass_fields__})


def _preprocessing(p: dict | None) -> tuple[Sam3Preprocessing, DescriptorPreprocessing]:
    """The exporter's preprocessing dicts (``sam3_preprocessing`` / ``dinov3_preprocessing``) as records."""
    p = p or {}
    return _pick(Sam3Preprocessing, p.get("sam3") or {}), _pick(DescriptorPreprocessing, p.get("dinov3") or {})


def _saliency_preprocessing(p: dict | None, graphs: dict) -> SaliencyPreprocessing | None:
    """The ``u2net`` graph's preprocessing record (``export/u2net.py``), only when the graph is packed."""
    return _pick(SaliencyPreprocessing, (p or {}).get(SALIENCY_GRAPH) or {}) if SALIENCY_GRAPH in graphs else None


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


def write_packed(out_path, graphs: dict[str, Path | KeptGraph], tokenizer: Path | MemberCopy | None, arrays: dict[str, np.ndarray],
                 objects: list[ObjectEntry], prompts: list[PromptEntry], cue_values: CueRecord, *,
                 model_info: dict, preprocessing: dict | None, precision: str, parity: dict | None = None,
                 extra_manifest: dict | None = None, identities: dict[str, dict] | None = None,
                 external_data: dict[str, list[Path]] | None = None) -> Path:
    """Write the manifest, graphs and arrays as one bundle: the one writer of the bundle contract."""
    files, specs = graph_members(graphs, identities, external_data)
    if tokenizer is not None:
        files[TOKENIZER_MEMBER] = tokenizer if isinstance(tokenizer, MemberCopy) else Path(tokenizer)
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
        saliency=_saliency_preprocessing(preprocessing, graphs),
        parity=parity or {},
        extra=dict(extra_manifest or {}),
    )
    return write_bundle(out_path, manifest, files, arrays)
