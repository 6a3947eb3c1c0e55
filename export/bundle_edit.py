"""Add, remove or replace objects of a bundle with the bundle's own graphs (`clon bundle add|remove|replace`).

The graphs do not depend on the objects; only the phrase embeddings, the template descriptors and the
object-set cue statistics do. An edit therefore keeps every graph member byte for byte, runs only the
new objects' phrases through the bundle's ``sam3_text`` graph and their templates through its ``dinov3``
graph (onnxruntime, torch-free), keeps the other objects' rows as stored, and recomputes the cue
statistics and weights of the new set: the same ``export/pack.py`` steps (``object_rows``, ``assemble``,
``write_packed``) a fresh pack takes, so an edited bundle equals a fresh export of the same set.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from clon.artifacts.bundle import Bundle, MemberCopy, read_bundle
from clon.artifacts.manifest import GENERIC_OBJECT_ID, TOKENIZER_MEMBER, CueRecord
from clon.artifacts.object_set import load_object, read_manifest
from clon.display import printable
from clon.errors import ClonError
from clon.export.pack import (
    OBJECT_ARRAYS, PROMPT_ARRAYS, KeptGraph, ObjectRows, assemble, describe_objects, write_packed,
)
from clon.runtime.sessions import SessionOptions


class BundleEditError(ClonError):
    """An add / remove / replace that cannot apply to this bundle and object set."""


@dataclass
class BundleGraphs:
    """A bundle's graphs as a re-pack needs them: the ones to run as (sha256-checked) cache files, every one as
    the same members byte for byte."""

    paths: dict[str, Path]
    kept: dict[str, KeptGraph]
    tokenizer: Path | MemberCopy | None
    external_data: dict[str, list[Path]]


def bundle_graphs(bundle: Bundle, names=None, run=None) -> BundleGraphs:
    """The graphs ``names`` (default: all) of ``bundle``. Those in ``run`` (default: all) are extracted to the cache
    (checked there); the others are copied member to member when written, checked against the bundle's sha256
    as they are copied: a graph that is only carried over costs no extraction and no separate hashing pass."""
    m = bundle.manifest
    names = list(m.graphs) if names is None else list(names)
    run = set(names if run is None else run) & set(names)
    paths = {g: bundle.graph_path(g) for g in names if g in run}
    external = {g: [paths[g].parent / e.rsplit("/", 1)[-1] for e in m.graphs[g].external_data] for g in paths}
    kept = {}
    for g in names:
        spec = m.graphs[g]
        members = (spec.member, *spec.external_data)
        kept[g] = KeptGraph(spec, {k: paths[g].parent / k.rsplit("/", 1)[-1] if g in paths else bundle.member_copy(k)
                                   for k in members})
    tokenizer = None
    if bundle.has(TOKENIZER_MEMBER) and "sam3_text" in names:
        tokenizer = bundle.member_path(TOKENIZER_MEMBER) if "sam3_text" in run else bundle.member_copy(TOKENIZER_MEMBER)
    return BundleGraphs(paths, kept, tokenizer, external)


def preprocessing_of(bundle: Bundle) -> dict:
    """The manifest's preprocessing records in the exporter's dict form (``pack._preprocessing`` reads it)."""
    m = bundle.manifest
    return {"sam3": asdict(m.sam3), "dinov3": asdict(m.descriptor), **({"u2net": asdict(m.saliency)} if m.saliency else {})}


def stored_rows(bundle: Bundle) -> tuple[tuple[str, ...], dict | None, list[ObjectRows]]:
    """The generic prompts with their rows, and every object's rows, as the bundle stores them."""
    m, arrays = bundle.manifest, bundle.arrays
    has_text = all(k in arrays for k in PROMPT_ARRAYS)
    rows_of = lambda idx: {k: arrays[k][idx] for k in PROMPT_ARRAYS} if has_text else {}  # noqa: E731
    generic_idx = [i for i, p in enumerate(m.prompts) if p.obj_id == GENERIC_OBJECT_ID]
    rows = []
    for o in m.objects:
        idx = [i for i, p in enumerate(m.prompts) if p.obj_id == o.obj_id]
        if o.e_app is None:
            raise BundleEditError(f"{bundle.path}: object {printable(o.name)!r} has no e_app in the manifest: "
                                  "re-export the bundle with `clon export`")
        rows.append(ObjectRows(o.obj_id, o.name, float(o.e_app), o.memory_source, tuple(m.prompts[i].text for i in idx),
                               {**{k: arrays[k][o.index] for k in OBJECT_ARRAYS}, **rows_of(np.array(idx, np.int64))}))
    generic = tuple(m.prompts[i].text for i in generic_idx)
    return generic, (rows_of(np.array(generic_idx, np.int64)) if has_text else None), rows


def set_objects(set_dir: str | Path, names=None) -> list[dict]:
    """The object set's ``manifest.json`` entries ({obj_id, name, ...}), all or those named, in set order."""
    listed = read_manifest(set_dir).get("objects", [])
    if names is None:
        return listed
    by_name = {o.get("name"): o for o in listed}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise BundleEditError(f"object set {set_dir} has no object {printable(missing[0])!r} "
                              f"(objects: {', '.join(printable(str(o.get('name'))) for o in listed)})")
    return [by_name[n] for n in names]


def _index(rows: list[ObjectRows], name: str, where) -> int:
    for i, r in enumerate(rows):
        if r.name == name:
            return i
    raise BundleEditError(f"{where}: bundle has no object {printable(name)!r} "
                          f"(objects: {', '.join(printable(r.name) for r in rows)})")


def _check_new(rows: list[ObjectRows], new: dict, where, replacing: str | None = None) -> None:
    """A new object may not take the id or the name of an object the bundle keeps."""
    for r in rows:
        if r.name == replacing:
            continue
        if r.obj_id == int(new["obj_id"]) or r.name == new.get("name"):
            hint = f"`clon bundle replace {where} {printable(r.name)} ...`" if r.name == new.get("name") else \
                "`clon onboard --add` gives a new object a free id"
            raise BundleEditError(f"{where}: bundle already has object {printable(r.name)!r} (obj_id {r.obj_id}); "
                                  f"the object set's {printable(str(new.get('name')))!r} has obj_id {new['obj_id']}: "
                                  f"use {hint}")


@dataclass
class EditResult:
    path: Path
    added: list[str]
    removed: list[str]
    old_cues: CueRecord
    new_cues: CueRecord
    notes: list[str]
    random_weights: bool = False


def edit_bundle(bundle_path, out_path, *, remove=(), add_from: str | Path | None = None, add_names=None,
                replace: str | None = None, session_options: SessionOptions | None = None) -> EditResult:
    """Remove the objects named ``remove``, add ``add_names`` of the set ``add_from`` (default: every object
    of the set the bundle lacks), or ``replace`` one object by the set's object of ``add_names[0]``
    (default: the same name); write the result to ``out_path`` with the bundle's graphs unchanged."""
    bundle = read_bundle(bundle_path)
    where = printable(str(bundle.path), 1000)
    generic, generic_arrays, rows = stored_rows(bundle)
    removed = [rows[_index(rows, n, where)].name for n in remove]
    rows = [r for r in rows if r.name not in removed]
    position = None
    if replace is not None:
        position = _index(rows, replace, where)
        add_names = list(add_names or [replace])
        if len(add_names) != 1:
            raise BundleEditError(f"replace {printable(replace)!r}: give one object of the set to put in its place, "
                                  f"got {len(add_names)}")
    new: list[dict] = []
    if add_from is not None:
        new = set_objects(add_from, add_names)
        if add_names is None:
            have = {(r.obj_id, r.name) for r in rows}
            new = [o for o in new if (int(o["obj_id"]), o.get("name")) not in have]
            if not new:
                raise BundleEditError(f"object set {add_from} has no object that {where} lacks: nothing to add "
                                      "(`clon bundle replace` changes an object the bundle has)")
        for o in new:
            _check_new(rows, o, where, replacing=replace)
    if not rows and not new:
        raise BundleEditError(f"{where}: removing {', '.join(map(printable, removed))} would leave no object")
    m = bundle.manifest
    graphs = bundle_graphs(bundle, run=[g for g in ("dinov3", "sam3_text") if new and g in m.graphs])
    patch_dtype = str(bundle.arrays["template_patches"].dtype)  # as the bundle stores them (float16 from clon export)
    fresh = _describe_new(add_from, new, graphs, patch_dtype, session_options) if new else []
    old_name = rows[position].name if position is not None else None
    if position is not None:
        rows[position:position + 1] = fresh
    else:
        rows += fresh
    have, views = bundle.arrays["template_cls"].shape[1], {r.arrays["template_cls"].shape[0] for r in fresh}
    if views - {have}:
        raise BundleEditError(f"{where}: its objects have {have} template views each, the set's new objects "
                              f"{sorted(views)}: onboard them with the same views (`clon onboard` defaults)")
    packed = assemble(generic, generic_arrays, rows)
    notes = []
    extra = dict(m.extra)
    if extra.pop("precision_gate", None) is not None:
        notes.append(f"{m.precision} bundle: the precision gate is not re-run on the new templates (it needs the "
                     f"fp32 descriptor graph); a fresh `clon export --precision {m.precision}` runs it")
    path = write_packed(out_path, graphs.kept, graphs.tokenizer, packed.arrays, packed.objects, packed.prompts, packed.cues,
                        model_info=m.models, preprocessing=preprocessing_of(bundle), precision=m.precision,
                        parity=m.parity, extra_manifest=extra)
    added = [r.name for r in fresh]
    return EditResult(Path(path), added, removed + ([old_name] if old_name else []), m.cues, packed.cues, notes,
                      m.random_weights)


def _describe_new(set_dir, entries: list[dict], graphs: BundleGraphs, patch_dtype: str, session_options) -> list[ObjectRows]:
    """The new objects through the bundle's own descriptor and text graphs (``pack.describe_objects``)."""
    objects = [load_object(set_dir, int(o["obj_id"])) for o in entries]
    rows, _ = describe_objects(objects, graphs.paths["dinov3"], graphs.paths.get("sam3_text"), graphs.tokenizer,
                               patch_dtype, session_options or SessionOptions())
    return rows


def cue_change_lines(old: CueRecord, new: CueRecord) -> list[str]:
    """How the object-set statistics and the cue weights moved (they belong to the whole set)."""
    f = lambda name: f"{name} {getattr(old, name):.3f} -> {getattr(new, name):.3f}"  # noqa: E731
    return [f"cue weights: {', '.join(f(k) for k in ('w_sem', 'w_app', 'w_geo'))}",
            f"set statistics: {', '.join(f(k) for k in ('s_dis', 'e_app', 'g_dis'))}"]
