"""Onboarding orchestration: object models -> templates, linguistic memory, e_app, g_dis -> object set.

Resumable: each object is written atomically with a fingerprint of its inputs and settings; a re-run
reuses every object whose fingerprint matches and redoes the rest. The manifest is removed at the start
and written last, so an interrupted run never leaves a folder that looks finished.

Into a set that already holds objects, what happens is explicit (:func:`plan_ids`): the same objects
again resume (or re-render with changed settings); ``add`` appends (new ids after the largest, the others
untouched); ``replace`` swaps one object keeping its id; anything else is refused, naming what is there.
The set's BOP ``models/`` folder is rewritten to list exactly the set's objects.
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
from clon.display import printable
from clon.errors import ClonError
from clon.fileio import file_sha256
from clon.onboarding import linguistic_memory as lm
from clon.onboarding import vlm
from clon.onboarding.meshes import ObjectModel, load_object_inputs, write_models_folder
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
    add: bool = False  # append to the set's objects (ids after the largest one)
    replace: str | None = None  # name or id of the one object the single input replaces (its id kept)


@dataclass
class OnboardReport:
    out: Path
    memory: ObjectSetMemory  # objects carry info/memory/e_app; templates are not kept in memory (None)
    rendered: list[int] = field(default_factory=list)  # obj_ids rendered in this run
    reused: list[int] = field(default_factory=list)  # obj_ids reused from a previous run
    render_seconds: dict[int, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)




def object_fingerprint(model: ObjectModel, config: OnboardConfig, index: int, vlm_extra: str = "") -> str:
    """Hash of everything an onboarded object depends on: mesh bytes, info, units, render + VLM settings."""
    payload = {
        "mesh_sha256": file_sha256(model.source),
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


def _same_object(record: dict, model: ObjectModel, digest: str) -> bool:
    """An existing object is the input again: same name, and the same mesh bytes where the set recorded them."""
    return record.get("name") == model.info.name and record.get("mesh_sha256", digest) == digest


def plan_ids(models: list[ObjectModel], existing: list[dict], config: OnboardConfig, set_dir: Path) -> list[dict]:
    """Give every input model its obj_id in the set (changes ``model.info.obj_id``); returns the existing
    objects kept as they are. Refuses, naming the set's objects, an onboarding that would silently change them."""
    digests = [file_sha256(m.source) for m in models]
    by_id = {int(r["obj_id"]): r for r in existing}
    if config.replace is not None:
        if len(models) != 1:
            raise OnboardingError(f"--replace {printable(config.replace, limit=60)} takes exactly one object, "
                                  f"got {len(models)}")
        target = osf.find_object(set_dir, existing, config.replace)
        models[0].info.obj_id = int(target["obj_id"])
        return [r for r in existing if int(r["obj_id"]) != models[0].info.obj_id]
    if config.add and existing:
        next_id = max(by_id) + 1
        taken: set[int] = set()
        for m, digest in zip(models, digests):
            same = [r for r in existing if r.get("name") == m.info.name]
            if same and not _same_object(same[0], m, digest):
                raise OnboardingError(f"{set_dir} already holds an object named '{printable(m.info.name, limit=60)}' "
                                      f"(id {same[0]['obj_id']}) made from another mesh: pass --replace "
                                      f"{printable(m.info.name, limit=60)} to swap it, or --names to add it under another name")
            if same:  # the same input added again (e.g. a re-run of an interrupted --add): it keeps its id
                m.info.obj_id = int(same[0]["obj_id"])
            else:
                m.info.obj_id, next_id = next_id, next_id + 1
            if m.info.obj_id in taken:
                raise OnboardingError(f"the inputs give two objects named '{printable(m.info.name, limit=60)}'; "
                                      "pass --names to tell them apart")
            taken.add(m.info.obj_id)
        return [r for r in existing if int(r["obj_id"]) not in taken]
    # the same ids and names again: a resume, or a re-render of edited meshes / changed settings (fingerprints)
    names = {m.info.obj_id: m.info.name for m in models}
    differ = [r for r in existing if names.get(int(r["obj_id"])) != r.get("name")]
    if differ:
        raise OnboardingError(f"{set_dir} already holds other objects ({osf.describe_objects(existing)}); pass --add to "
                              "append the inputs to them, or --replace NAME to swap one object (`clon objects list` "
                              "shows them, `clon objects remove` drops one)")
    return []


def _check_set_settings(manifest: dict | None, config: OnboardConfig, set_dir: Path) -> None:
    """An object added to a set is described with the set's own metadata tag (paper Rule 2 is set-level)."""
    if manifest is not None and (config.add or config.replace is not None) \
            and (manifest.get("metadata") or None) != (config.metadata or None):
        raise OnboardingError(f"{set_dir} was onboarded with --metadata {printable(manifest.get('metadata'), limit=60)!r}, "
                              f"this run gives {printable(config.metadata, limit=60)!r}: pass the set's tag")


def _summary(obj: OnboardedObject) -> OnboardedObject:
    return OnboardedObject(info=obj.info, templates=None, memory=obj.memory, model_points_mm=None, e_app=obj.e_app)


def onboard(inputs: list, config: OnboardConfig) -> OnboardReport:
    """Onboard an object set (BOP models folder or mesh files) into ``config.out``."""
    out = Path(config.out)
    if config.add and config.replace is not None:
        raise OnboardingError("give either --add or --replace NAME, not both")
    models = load_object_inputs(inputs, config.units, config.names)
    ids = [m.info.obj_id for m in models]
    if len(set(ids)) != len(ids):
        raise OnboardingError(f"duplicate object ids in the input: {ids}")
    manifest = osf.read_manifest(out) if (out / osf.MANIFEST).is_file() else None
    existing = osf.existing_objects(out)
    if config.replace is not None and not existing:
        raise OnboardingError(f"--replace {printable(config.replace, limit=60)}: {out} holds no onboarded objects to replace")
    _check_set_settings(manifest, config, out)
    kept = plan_ids(models, existing, config, out)
    backend = vlm.parse_vlm_spec(config.vlm)
    vlm_extra = ""
    if isinstance(backend, vlm.JsonMemory):
        vlm_extra = file_sha256(backend.path)
        for i, m in enumerate(models):  # every object must have phrases: fail before rendering anything
            backend.phrases_for(m.info, i)
    prints = {m.info.obj_id: object_fingerprint(m, config, i, vlm_extra) for i, m in enumerate(models)}

    out.mkdir(parents=True, exist_ok=True)
    osf.invalidate_manifest(out)
    osf.remove_partial(out)
    todo = {m.info.obj_id for m in models if not osf.finished_object(out, m.info.obj_id, prints[m.info.obj_id])}
    if todo and backend is not None:
        backend.check()  # e.g. VLM server down -> error before any rendering

    report = OnboardReport(out=out, memory=None, reused=[int(r["obj_id"]) for r in kept])  # kept as they are
    summaries: list[OnboardedObject] = [osf.read_object_summary(out, int(r["obj_id"])) for r in kept]
    _render_or_reuse(models, todo, prints, backend, config, out, report, summaries)
    report.memory = _write_set(out, models, kept, summaries, manifest, backend, config, inputs, report)
    return report


def _render_or_reuse(models, todo, prints, backend, config: OnboardConfig, out: Path, report: OnboardReport,
                     summaries: list[OnboardedObject]) -> None:
    """Render the objects in ``todo`` (one renderer for all), read the others back; appends to ``summaries``."""
    import warnings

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
                            extra={"source": str(model.source), "units": model.units, "render_seconds": round(seconds, 3),
                                   "mesh_sha256": file_sha256(model.source)})
            report.rendered.append(oid)
            report.render_seconds[oid] = seconds
            summaries.append(_summary(obj))
            del obj
    finally:
        if renderer is not None:
            renderer.close()


def _write_set(out: Path, models, kept, summaries: list[OnboardedObject], manifest, backend,
               config: OnboardConfig, inputs: list, report: OnboardReport) -> ObjectSetMemory:
    """The set-level files once every object is on disk: models/ folder, stray objects removed, manifest."""
    summaries.sort(key=lambda o: o.info.obj_id)
    keep_ids = {o.info.obj_id for o in summaries}
    old_info = osf.read_models_info(out)
    missing = sorted(int(r["obj_id"]) for r in kept if str(r["obj_id"]) not in old_info)
    if missing:
        report.warnings.append(f"{out / osf.MODELS_DIR} has no model of objects {missing} (onboarded before sets had "
                               "a models folder): re-run their onboarding, or `clon synth --models` will leave them out")
    write_models_folder(out / osf.MODELS_DIR, models, kept={k: v for k, v in old_info.items() if int(k) in keep_ids})
    osf.remove_stray_objects(out, keep_ids)
    e, g = osf.set_statistics(summaries)
    earlier = manifest if manifest is not None and kept else None  # add/replace: the set-level fields stay
    generic = tuple(earlier["generic_prompts"]) if earlier and "generic_prompts" in earlier else lm.generic_prompts_for(backend)
    memory = ObjectSetMemory(objects=summaries, e_app=e, g_dis=g, metadata=config.metadata,
                             generic_prompts=generic, clon_version=__version__)
    settings = (earlier or {}).get("onboarding")
    prior_inputs = [str(p) for p in settings.get("inputs", [])] if isinstance(settings, dict) else []

    osf.write_manifest(out, memory, extra={"onboarding": {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "inputs": [*prior_inputs, *(str(p) for p in inputs if str(p) not in prior_inputs)],
        "units": config.units, "vlm": config.vlm or "fallback",
        "image_size": [TEMPLATE_WIDTH, TEMPLATE_HEIGHT], "K": LINEMOD_K.tolist(),
        "camera_distance": f"{config.distance_mm} mm" if config.distance_mm else f"{DISTANCE_PER_DIAMETER} x diameter",
        "viewpoints": "icosphere level 1 (42), cameras look at the 3D box centre",
        "note": "s_dis and the cue weights are computed by `clon export` (DINOv3 class tokens)",
    }})
    return memory
