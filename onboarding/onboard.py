"""Onboarding orchestration: object models -> templates, linguistic memory, e_app, g_dis -> object set.

Resumable: each object is written atomically with a fingerprint of its inputs and settings; a re-run
reuses every object whose fingerprint matches and redoes the rest. The manifest is removed at the start
and written last, so an interrupted run never leaves a folder that looks finished.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from clon import __version__
from clon.artifacts import object_set as osf
from clon.artifacts.object_set import ObjectSetMemory, OnboardedObject
from clon.errors import ClonError
from clon.onboarding import linguistic_memory as lm
from clon.onboarding import vlm
from clon.onboarding.meshes import ObjectModel, load_object_inputs
from clon.artifacts import cue_weights as cues
from clon.onboarding.render import (DISTANCE_PER_DIAMETER, LINEMOD_K, TEMPLATE_HEIGHT, TEMPLATE_WIDTH, SceneRenderer,
                                    render_templates)

N_MODEL_POINTS = 2048
RENDER_VERSION = 1  # bump when the template renderer changes, to invalidate reused objects


class OnboardingError(ClonError):
    """Onboarding could not produce a valid object (e.g. a template view without the object)."""


@dataclass
class OnboardConfig:
    out: Path
    vlm: str = "fallback"
    metadata: str | None = None
    units: str = "mm"
    names: list[str] | None = None
    distance_mm: float | None = None
    n_points: int = N_MODEL_POINTS
    previews: bool = True
    progress: bool = True


@dataclass
class OnboardReport:
    out: Path
    memory: ObjectSetMemory  # objects carry info/memory/e_app; templates are not kept in memory (None)
    rendered: list[int] = field(default_factory=list)  # obj_ids rendered in this run
    reused: list[int] = field(default_factory=list)  # obj_ids reused from a previous run
    render_seconds: dict[int, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def object_fingerprint(model: ObjectModel, config: OnboardConfig, index: int, vlm_extra: str = "") -> str:
    """Hash of everything an onboarded object depends on: mesh bytes, info, units, render + VLM settings."""
    payload = {
        "mesh_sha256": _file_digest(model.source),
        "obj_id": model.info.obj_id, "name": model.info.name, "index": index,
        "diameter_mm": round(model.info.diameter_mm, 6),
        "bbox": [round(float(x), 6) for x in np.concatenate([model.info.bbox_min_mm, model.info.bbox_size_mm])],
        "units": model.units, "render_version": RENDER_VERSION, "size": [TEMPLATE_WIDTH, TEMPLATE_HEIGHT],
        "K": LINEMOD_K.round(6).tolist(), "distance": config.distance_mm or f"{DISTANCE_PER_DIAMETER}*diameter",
        "n_points": config.n_points, "vlm": config.vlm or "fallback", "vlm_extra": vlm_extra,
        "metadata": config.metadata or "", "schema": osf.OBJECT_SET_SCHEMA,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def sample_model_points(mesh, n: int = N_MODEL_POINTS, seed: int = 0) -> np.ndarray:
    """Deterministic area-weighted surface samples (model frame, mm) for the geometric score."""
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, dtype=np.float32)


def onboard_object(model: ObjectModel, index: int, backend, config: OnboardConfig, renderer) -> tuple[OnboardedObject, float]:
    """Render, describe and measure one object; returns it and its render time (s)."""
    timing: list = []
    templates = render_templates(model.mesh, model.info.diameter_mm, renderer=renderer,
                                 distance_mm=config.distance_mm, timing=timing)
    empty = np.flatnonzero(~templates.mask.reshape(templates.n_views, -1).any(axis=1))
    if empty.size:
        raise OnboardingError(f"object {model.info.obj_id} ({model.info.name}, {model.source}): template views "
                              f"{empty.tolist()} show nothing; check the mesh units (--units) and diameter")
    e_app_obj = float(np.mean(cues.view_entropies(templates.rgb, templates.mask)))
    memory = lm.build_memory(templates, model.info, index, backend, config.metadata)
    obj = OnboardedObject(info=model.info, templates=templates, memory=memory,
                          model_points_mm=sample_model_points(model.mesh, config.n_points), e_app=e_app_obj)
    return obj, timing[0].seconds


def _summary(obj: OnboardedObject) -> OnboardedObject:
    return OnboardedObject(info=obj.info, templates=None, memory=obj.memory, model_points_mm=None, e_app=obj.e_app)


def onboard(inputs: list, config: OnboardConfig) -> OnboardReport:
    """Onboard an object set (BOP models folder or mesh files) into ``config.out``."""
    import warnings

    out = Path(config.out)
    models = load_object_inputs(inputs, config.units, config.names)
    ids = [m.info.obj_id for m in models]
    if len(set(ids)) != len(ids):
        raise OnboardingError(f"duplicate object ids in the input: {ids}")
    backend = vlm.parse_vlm_spec(config.vlm)
    vlm_extra = ""
    if isinstance(backend, vlm.JsonMemory):
        vlm_extra = _file_digest(backend.path)
        for i, m in enumerate(models):  # every object must have phrases: fail before rendering anything
            backend.phrases_for(m.info, i)
    prints = {m.info.obj_id: object_fingerprint(m, config, i, vlm_extra) for i, m in enumerate(models)}

    out.mkdir(parents=True, exist_ok=True)
    osf.invalidate_manifest(out)
    osf.remove_partial(out)
    todo = {m.info.obj_id for m in models if not osf.finished_object(out, m.info.obj_id, prints[m.info.obj_id])}
    if todo and backend is not None:
        backend.check()  # e.g. VLM server down -> error before any rendering

    report = OnboardReport(out=out, memory=None)
    summaries: list[OnboardedObject] = []
    renderer = None
    try:
        bar = tqdm(list(enumerate(models)), desc="onboarding", unit="obj", disable=not config.progress)
        for index, model in bar:
            oid = model.info.obj_id
            bar.set_postfix_str(model.info.name)
            if oid not in todo:
                record = osf.read_object_record(out, oid)
                mem = json.loads((out / osf.object_dir_name(oid) / osf.MEMORY_FILE).read_text())
                summaries.append(OnboardedObject(info=model.info, templates=None, memory=osf.LinguisticMemory(**mem),
                                                 model_points_mm=None, e_app=float(record["e_app"])))
                report.reused.append(oid)
                continue
            if renderer is None:
                renderer = SceneRenderer(TEMPLATE_WIDTH, TEMPLATE_HEIGHT, LINEMOD_K)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                obj, seconds = onboard_object(model, index, backend, config, renderer)
            renderer.clear_cache()
            for w in caught:
                report.warnings.append(str(w.message))
                if config.progress:
                    tqdm.write(f"warning: {w.message}")
            osf.save_object(out, obj, fingerprint=prints[oid], previews=config.previews,
                            extra={"source": str(model.source), "units": model.units, "render_seconds": round(seconds, 3)})
            report.rendered.append(oid)
            report.render_seconds[oid] = seconds
            summaries.append(_summary(obj))
            del obj
    finally:
        if renderer is not None:
            renderer.close()

    g = cues.g_dis(np.stack([m.info.bbox_size_mm for m in models]))
    e = float(np.mean([s.e_app for s in summaries]))  # every object has the same N_T views
    memory = ObjectSetMemory(objects=summaries, e_app=e, g_dis=g, metadata=config.metadata,
                             generic_prompts=lm.generic_prompts_for(backend), clon_version=__version__)

    osf.write_manifest(out, memory, extra={"onboarding": {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "inputs": [str(p) for p in inputs], "units": config.units, "vlm": config.vlm or "fallback",
        "image_size": [TEMPLATE_WIDTH, TEMPLATE_HEIGHT], "K": LINEMOD_K.tolist(),
        "camera_distance": f"{config.distance_mm} mm" if config.distance_mm else f"{DISTANCE_PER_DIAMETER} x diameter",
        "viewpoints": "icosphere level 1 (42), cameras look at the 3D box centre",
        "note": "s_dis and the cue weights are computed by `clon export` (DINOv3 class tokens)",
    }})
    report.memory = memory
    return report
