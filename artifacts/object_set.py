"""The onboarded object set: what ``clon onboard`` writes and ``clon export`` reads (torch-free).

Units: millimetres for every length (BOP convention: model points, poses, depth), OpenCV camera
convention (x right, y down, z forward), ``R, t`` map model coordinates to camera coordinates
(``x_cam = R @ x_model + t``).

On-disk layout (``manifest.json`` is written last, so a folder without it is not a finished set)::

    OBJECT_SET/
      manifest.json                 format "clon-object-set", schema, clon_version, metadata tag,
                                    generic_prompts, e_app, g_dis, n_templates, objects [{obj_id, name,
                                    dir, e_app, phrases, memory_source}], onboarding settings
      obj_000001/
        templates.json              schema-2 templates, BOP-style (like BOP's scene_camera/scene_gt):
                                    n_views, image_size [W,H], cam_K [9], depth_scale (depth png x
                                    depth_scale = mm), views [{cam_R_m2c [9], cam_t_m2c [3] (mm)}]
                                    (V = 42, 640 x 480, LINEMOD K by default; floats round-trip exactly)
        rgb/VVVVVV.png              8-bit RGB template view VVVVVV (lossless)
        depth/VVVVVV.png            16-bit depth, 0 = background (depth_scale 0.1 mm unless the farthest
                                    point needs a coarser one; at most 2 mm, i.e. <= 1 mm error)
        mask/VVVVVV.png             8-bit object mask 0/255 (read back as bool)
        model_points.safetensors    points_mm f32 [N,3] (surface samples, model frame)
        memory.json                 LinguisticMemory (phrases + provenance + raw VLM answer)
        object.json                 ObjectInfo + e_app of this object + fingerprint of its inputs and
                                    settings; written last = object complete
        views/                      PNG previews for people (not read back): templates.png contact
                                    sheet, memory_view_XX.png = the views shown to the VLM
      models/                       BOP models folder of the set's objects (``clon synth --models``):
                                    obj_XXXXXX.ply (mm, the mesh as onboarded, vertex colours) and
                                    models_info.json (diameter, min_*, size_*, symmetries where known)

Schema 1 (clon <= this change) kept the templates uncompressed in ``templates.safetensors`` (rgb u8
[V,H,W,3], depth_mm f32 [V,H,W], mask u8 [V,H,W], R, t_mm, K; about 100 MB per object); it is still
read, and a re-run of ``clon onboard`` on such a set re-renders its objects in schema 2.

Atomicity: an object is built in a hidden ``.obj_XXXXXX.tmp-<pid>`` folder and renamed into place,
so an ``obj_XXXXXX`` folder is either complete or absent; a re-run removes the manifest first,
reuses objects whose fingerprint matches, deletes hidden leftovers and writes the manifest last.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from clon import __version__, decode_check
from clon.artifacts import bop_dataset
from clon.artifacts import cue_weights
from clon.artifacts.manifest import GENERIC_PROMPTS
from clon.display import printable
from clon.errors import ClonError, exception_reason, funnel_errors
from clon.fileio import loads_json_strict, write_bytes_atomic, write_text_atomic

OBJECT_SET_SCHEMA = 2  # 2: PNG templates (rgb/, depth/ 16-bit, mask/) + templates.json
MAX_TEMPLATE_SIDE = 8192  # templates are rendered at 640 x 480; bounds the buffers a crafted templates.json asks for
READABLE_SCHEMAS = (1, 2)
N_TEMPLATES = 42
N_MEMORY_VIEWS = 10
MAX_PHRASES = 4
MAX_PHRASE_WORDS = 4


@dataclass
class ObjectInfo:
    """One object of the set, in BOP terms (``models_info.json``)."""

    obj_id: int
    name: str
    diameter_mm: float
    bbox_min_mm: np.ndarray  # [3] model-frame box corner (min_x, min_y, min_z)
    bbox_size_mm: np.ndarray  # [3] (size_x, size_y, size_z)


@dataclass
class Templates:
    """The N_T rendered RGB-D views of one object, with the pose and intrinsics of each view."""

    rgb: np.ndarray  # uint8 [V,H,W,3]
    depth_mm: np.ndarray  # float32 [V,H,W], 0 where no object
    mask: np.ndarray  # bool [V,H,W]
    R: np.ndarray  # float64 [V,3,3] model -> camera
    t_mm: np.ndarray  # float64 [V,3]
    K: np.ndarray  # float64 [3,3]

    @property
    def n_views(self) -> int:
        return int(self.rgb.shape[0])


@dataclass
class LinguisticMemory:
    """L_c: the noun phrases that steer SAM 3 for one object, with where they came from."""

    phrases: list[str]
    source: str  # e.g. "qwen2.5-vl:<id>", "openai:<url>#<model>", "json:<file>", "colour-fallback"
    prompt: str = ""  # the exact text sent to the VLM ("" for json / fallback)
    raw_answer: str | None = None  # the VLM's answer verbatim, for audit
    view_ids: list[int] = field(default_factory=list)  # template views shown to the VLM
    warning: str | None = None  # e.g. why the colour fallback was used


@dataclass
class OnboardedObject:
    info: ObjectInfo
    templates: Templates
    memory: LinguisticMemory
    model_points_mm: np.ndarray  # float32 [N,3]
    e_app: float  # mean normalised HS entropy over this object's views


@dataclass
class ObjectSetMemory:
    """M_C before export: everything onboarding derives from the CAD models alone.

    ``s_dis`` needs DINOv3 class tokens and is computed by the exporter, which then fixes
    (w_sem, w_app, w_geo) with ``clon.artifacts.cue_weights.cue_weights``.
    """

    objects: list[OnboardedObject]
    e_app: float  # set-level texture score (mean over all objects and views)
    g_dis: float  # geometric discriminability from centre-aligned 3D boxes
    metadata: str | None = None  # set-level tag, e.g. "industrial object"
    generic_prompts: tuple[str, ...] = GENERIC_PROMPTS
    clon_version: str = ""
    schema: int = OBJECT_SET_SCHEMA


# ----------------------------------------------------------------------------------------------
# Reading and writing (torch-free: numpy, safetensors, json, cv2)


MANIFEST = "manifest.json"
OBJECT_JSON = "object.json"
TEMPLATES_JSON = "templates.json"  # schema 2
TEMPLATE_DIRS = ("rgb", "depth", "mask")  # schema 2: one PNG per view in each
LEGACY_TEMPLATES_FILE = "templates.safetensors"  # schema 1
# depth png x depth_scale = mm. BOP writes 16-bit depth with a per-image depth_scale (docs/bop_datasets_format.md);
# the first scale whose 65535 steps reach the farthest template pixel is used, 2 mm at most (<= 1 mm rounding error).
DEPTH_SCALES_MM = (0.1, 0.2, 0.5, 1.0, 2.0)
POINTS_FILE = "model_points.safetensors"
MEMORY_FILE = "memory.json"
VIEWS_DIR = "views"
_TMP_TAG = ".tmp-"
PNG_COMPRESSION = 3  # zlib level of the template PNGs (OpenCV IMWRITE_PNG_COMPRESSION 0..9)


class ObjectSetError(ClonError):
    """An onboarded object set folder is missing, unfinished or inconsistent."""


def object_dir_name(obj_id: int) -> str:
    return f"obj_{int(obj_id):06d}"


def _read_json(path: Path):
    """A JSON file of the set; a key given twice (``json`` keeps the last silently), bad UTF-8 or syntax,
    nesting past the recursion limit or an unreadable file is an ObjectSetError naming the file."""
    with funnel_errors(f"{path}: unreadable or malformed JSON", ObjectSetError):
        return loads_json_strict(path.read_bytes())


def _info_to_json(info: ObjectInfo) -> dict:
    return {"obj_id": int(info.obj_id), "name": info.name, "diameter_mm": float(info.diameter_mm),
            "bbox_min_mm": [float(x) for x in info.bbox_min_mm], "bbox_size_mm": [float(x) for x in info.bbox_size_mm]}


def _info_from_json(d: dict, where: Path) -> ObjectInfo:
    try:
        return ObjectInfo(int(d["obj_id"]), str(d["name"]), float(d["diameter_mm"]),
                          np.asarray(d["bbox_min_mm"], np.float64), np.asarray(d["bbox_size_mm"], np.float64))
    except (KeyError, TypeError, ValueError) as exc:
        raise ObjectSetError(f"{where}: malformed object info ({exc!r}); expected obj_id, name, diameter_mm, "
                             "bbox_min_mm, bbox_size_mm") from exc


def _contact_sheet(rgb: np.ndarray, cols: int = 7, thumb_w: int = 160) -> np.ndarray:
    import cv2

    V, H, W, _ = rgb.shape
    th = max(1, round(H * thumb_w / W))
    rows = -(-V // cols)
    sheet = np.zeros((rows * th, cols * thumb_w, 3), np.uint8)
    for v in range(V):
        r, c = divmod(v, cols)
        sheet[r * th:(r + 1) * th, c * thumb_w:(c + 1) * thumb_w] = cv2.resize(rgb[v], (thumb_w, th), interpolation=cv2.INTER_AREA)
    return sheet


def depth_scale_for(depth_mm: np.ndarray) -> float:
    """The finest of ``DEPTH_SCALES_MM`` at which the farthest depth fits a uint16 png."""
    far = float(np.max(depth_mm, initial=0.0))
    for scale in DEPTH_SCALES_MM:
        if far / scale <= 65535:
            return scale
    raise ObjectSetError(f"template depth reaches {far:.0f} mm, beyond 16-bit depth at {DEPTH_SCALES_MM[-1]} mm "
                         f"per step ({65535 * DEPTH_SCALES_MM[-1]:.0f} mm); check the mesh units (--units)")


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]):
        raise ObjectSetError(f"{path}: could not write the PNG")


def write_templates(obj_dir: Path, t: Templates) -> float:
    """Schema-2 templates into ``obj_dir``: rgb/, depth/ (16-bit), mask/ PNGs + templates.json; returns depth_scale."""
    depth = np.asarray(t.depth_mm, np.float64)
    scale = depth_scale_for(depth)
    q = np.clip(np.rint(depth / scale), 0, 65535).astype(np.uint16)
    q[(q == 0) & (depth > 0)] = 1  # a pixel with depth stays a pixel with depth (mask == depth > 0)
    for sub in TEMPLATE_DIRS:
        (obj_dir / sub).mkdir()
    for v in range(t.n_views):
        name = f"{v:06d}.png"
        _write_png(obj_dir / "rgb" / name, np.ascontiguousarray(t.rgb[v][..., ::-1], np.uint8))
        _write_png(obj_dir / "depth" / name, q[v])
        _write_png(obj_dir / "mask" / name, np.where(t.mask[v], 255, 0).astype(np.uint8))
    meta = {"n_views": t.n_views, "image_size": [int(t.rgb.shape[2]), int(t.rgb.shape[1])],
            "cam_K": [float(x) for x in np.asarray(t.K, np.float64).reshape(-1)], "depth_scale": scale,
            "views": [{"cam_R_m2c": [float(x) for x in np.asarray(t.R[v], np.float64).reshape(-1)],
                       "cam_t_m2c": [float(x) for x in np.asarray(t.t_mm[v], np.float64).reshape(-1)]}
                      for v in range(t.n_views)]}
    (obj_dir / TEMPLATES_JSON).write_text(json.dumps(meta, indent=1))
    return scale


def _read_png(path: Path, shape: tuple, dtype) -> np.ndarray:
    """One template PNG, its size and channels checked from the header before it is decoded."""
    import cv2

    ch = shape[2] if len(shape) == 3 else 1
    try:
        img = decode_check.read_image_file(path, cv2.IMREAD_UNCHANGED, ObjectSetError, channels=(ch, ch), hw=shape[:2],
                                           what="template")
    except ObjectSetError as exc:
        why = str(exc).removeprefix(f"{path}: ")
        raise ObjectSetError(f"{path}: missing or not a readable PNG ({why}); re-run `clon onboard` on this set") from None
    if img.shape != shape or img.dtype != dtype:
        raise ObjectSetError(f"{path}: expected {np.dtype(dtype).name} {list(shape)}, got {img.dtype.name} {list(img.shape)}")
    return img


def read_templates(obj_dir: Path) -> Templates:
    """Schema-2 templates of ``obj_dir`` (inverse of :func:`write_templates`; depth in float32 mm)."""
    path = obj_dir / TEMPLATES_JSON
    meta = _read_json(path)
    try:
        V, (W, H) = int(meta["n_views"]), meta["image_size"]
        scale = float(meta["depth_scale"])
        K = np.asarray(meta["cam_K"], np.float64).reshape(3, 3)
        R = np.asarray([e["cam_R_m2c"] for e in meta["views"]], np.float64).reshape(V, 3, 3)
        t = np.asarray([e["cam_t_m2c"] for e in meta["views"]], np.float64).reshape(V, 3)
        if not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_TEMPLATE_SIDE for v in (W, H)):
            raise ValueError(f"image_size {[W, H]!r:.60} is not two integers from 1 to {MAX_TEMPLATE_SIDE}")
        if not (V >= 1 and math.isfinite(scale) and scale > 0):
            raise ValueError(f"n_views {V} / depth_scale {scale} out of range")
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as exc:
        raise ObjectSetError(f"{path}: unreadable or malformed ({exception_reason(exc)}); expected n_views, image_size, "
                             "cam_K, depth_scale, views [{cam_R_m2c, cam_t_m2c}]") from None
    rgb = np.empty((V, H, W, 3), np.uint8)
    depth = np.empty((V, H, W), np.float32)
    mask = np.empty((V, H, W), bool)
    for v in range(V):
        name = f"{v:06d}.png"
        rgb[v] = _read_png(obj_dir / "rgb" / name, (H, W, 3), np.uint8)[..., ::-1]
        depth[v] = _read_png(obj_dir / "depth" / name, (H, W), np.uint16).astype(np.float32) * np.float32(scale)
        mask[v] = _read_png(obj_dir / "mask" / name, (H, W), np.uint8) > 127
    return Templates(rgb=rgb, depth_mm=depth, mask=mask, R=R, t_mm=t, K=K)


def _read_legacy_templates(obj_dir: Path) -> Templates:
    """Schema-1 templates: one uncompressed ``templates.safetensors``."""
    from safetensors.numpy import load_file

    path = obj_dir / LEGACY_TEMPLATES_FILE
    try:
        tt = load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for truncated files
        raise ObjectSetError(f"{path}: could not read the templates ({exc}); re-run `clon onboard` on this set") from exc
    missing = {"rgb", "depth_mm", "mask", "R", "t_mm", "K"} - set(tt)
    if missing:
        raise ObjectSetError(f"{path}: missing tensors {sorted(missing)}")
    V = tt["rgb"].shape[0]
    shapes_ok = (tt["rgb"].ndim == 4 and tt["depth_mm"].shape == tt["rgb"].shape[:3] and tt["mask"].shape == tt["rgb"].shape[:3]
                 and tt["R"].shape == (V, 3, 3) and tt["t_mm"].shape == (V, 3) and tt["K"].shape == (3, 3))
    if not shapes_ok:
        raise ObjectSetError(f"{path}: inconsistent shapes "
                             f"{ {k: tuple(v.shape) for k, v in tt.items()} }; expected rgb [V,H,W,3], depth/mask [V,H,W], "
                             "R [V,3,3], t_mm [V,3], K [3,3]")
    return Templates(rgb=tt["rgb"], depth_mm=tt["depth_mm"], mask=tt["mask"].astype(bool), R=tt["R"], t_mm=tt["t_mm"], K=tt["K"])


def _template_files(schema) -> tuple[str, ...]:
    return (LEGACY_TEMPLATES_FILE,) if schema == 1 else (TEMPLATES_JSON,)


def save_object(set_dir: str | Path, obj: OnboardedObject, fingerprint: str = "", previews: bool = True,
                extra: dict | None = None) -> Path:
    """Write one onboarded object as ``set_dir/obj_XXXXXX/`` atomically.

    Everything is written into a hidden temporary folder that is renamed into place at the end, and
    ``object.json`` is its last file: an ``obj_XXXXXX`` folder either is complete or does not exist.
    ``fingerprint`` identifies the inputs/settings it was made from (see :func:`finished_object`).
    """
    from safetensors.numpy import save_file

    set_dir = Path(set_dir)
    set_dir.mkdir(parents=True, exist_ok=True)
    name = object_dir_name(obj.info.obj_id)
    final = set_dir / name
    tmp = set_dir / f".{name}{_TMP_TAG}{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    t = obj.templates
    write_templates(tmp, t)
    save_file({"points_mm": np.ascontiguousarray(obj.model_points_mm, np.float32)}, str(tmp / POINTS_FILE))
    (tmp / MEMORY_FILE).write_text(json.dumps(asdict(obj.memory), indent=2, ensure_ascii=False))
    if previews:
        import cv2

        (tmp / VIEWS_DIR).mkdir()
        cv2.imwrite(str(tmp / VIEWS_DIR / "templates.png"), _contact_sheet(t.rgb)[..., ::-1])
        for v in obj.memory.view_ids:
            cv2.imwrite(str(tmp / VIEWS_DIR / f"memory_view_{v:02d}.png"), t.rgb[v][..., ::-1])
    record = {**_info_to_json(obj.info), "e_app": float(obj.e_app), "n_views": t.n_views,
              "image_size": [int(t.rgb.shape[2]), int(t.rgb.shape[1])], "fingerprint": fingerprint,
              "schema": OBJECT_SET_SCHEMA, **(extra or {})}
    (tmp / OBJECT_JSON).write_text(json.dumps(record, indent=2, ensure_ascii=False))
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def read_object_record(set_dir: str | Path, obj_id: int) -> dict | None:
    """The ``object.json`` of a finished object, or None if the object is not (completely) there."""
    d = Path(set_dir) / object_dir_name(obj_id)
    try:
        record = _read_json(d / OBJECT_JSON)
    except ObjectSetError:
        return None  # load_object names what is wrong with it
    if not isinstance(record, dict):
        return None
    if not all((d / f).is_file() for f in (*_template_files(record.get("schema")), POINTS_FILE, MEMORY_FILE)):
        return None
    return record


def finished_object(set_dir: str | Path, obj_id: int, fingerprint: str) -> bool:
    """True if ``obj_XXXXXX`` is complete and was made from the same inputs/settings (reusable)."""
    record = read_object_record(set_dir, obj_id)
    return record is not None and record.get("fingerprint") == fingerprint and record.get("schema") == OBJECT_SET_SCHEMA


def remove_partial(set_dir: str | Path) -> list[Path]:
    """Delete leftovers of interrupted writes (hidden ``.*.tmp-*`` files/folders); returns them."""
    removed = []
    set_dir = Path(set_dir)
    if not set_dir.is_dir():
        return removed
    for p in set_dir.iterdir():
        if p.name.startswith(".") and _TMP_TAG in p.name:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
            removed.append(p)
    return removed


def invalidate_manifest(set_dir: str | Path) -> None:
    """Remove ``manifest.json`` before changing a set, so it never looks finished mid-run."""
    p = Path(set_dir) / MANIFEST
    if p.exists():
        p.unlink()


def write_manifest(set_dir: str | Path, memory: ObjectSetMemory, extra: dict | None = None) -> Path:
    """Write ``manifest.json`` (last step of onboarding: its presence marks a finished set)."""
    set_dir = Path(set_dir)
    for o in memory.objects:
        if read_object_record(set_dir, o.info.obj_id) is None:
            raise ObjectSetError(f"{set_dir}: object {o.info.obj_id} ({printable(o.info.name)}) is not completely written; "
                                 "cannot write the manifest")
    manifest = {
        "format": "clon-object-set",
        "schema": int(memory.schema),
        "clon_version": memory.clon_version,
        "metadata": memory.metadata,
        "generic_prompts": list(memory.generic_prompts),
        "e_app": float(memory.e_app),
        "g_dis": float(memory.g_dis),
        "n_templates": N_TEMPLATES,
        "objects": [{"obj_id": int(o.info.obj_id), "name": o.info.name, "dir": object_dir_name(o.info.obj_id),
                     "e_app": float(o.e_app), "phrases": list(o.memory.phrases), "memory_source": o.memory.source}
                    for o in memory.objects],
        **(extra or {}),
    }
    path = set_dir / MANIFEST
    write_text_atomic(path, json.dumps(manifest, indent=2, ensure_ascii=False))
    return path


def read_manifest(set_dir: str | Path) -> dict:
    set_dir = Path(set_dir)
    if not set_dir.is_dir():
        raise ObjectSetError(f"object set folder not found: {set_dir}")
    path = set_dir / MANIFEST
    if not path.is_file():
        raise ObjectSetError(f"{set_dir} is not a finished object set: {MANIFEST} is missing "
                             "(onboarding was interrupted or never run; re-run `clon onboard ... --out` on it)")
    manifest = _read_json(path)
    if not isinstance(manifest, dict):
        raise ObjectSetError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != "clon-object-set":
        raise ObjectSetError(f"{path}: format is {manifest.get('format')!r}, expected 'clon-object-set'")
    if manifest.get("schema") not in READABLE_SCHEMAS:
        raise ObjectSetError(f"{path}: schema {manifest.get('schema')} is not supported (this clon reads schemas "
                             f"{', '.join(map(str, READABLE_SCHEMAS))}); re-run `clon onboard ... --out {set_dir}`")
    return manifest


def load_object(set_dir: str | Path, obj_id: int) -> OnboardedObject:
    """Read one ``obj_XXXXXX`` folder back (mask as bool), of schema 2 (PNGs) or 1 (safetensors)."""
    from safetensors.numpy import load_file

    d = Path(set_dir) / object_dir_name(obj_id)
    record = read_object_record(set_dir, obj_id)
    if record is None and (d / OBJECT_JSON).is_file():
        _read_json(d / OBJECT_JSON)  # raises what is wrong with it (duplicate key, syntax, ...)
    if record is None:
        raise ObjectSetError(f"{d}: object {obj_id} is missing or incomplete (need {OBJECT_JSON}, {TEMPLATES_JSON} "
                             f"with {'/, '.join(TEMPLATE_DIRS)}/, {POINTS_FILE}, {MEMORY_FILE}); re-run `clon onboard`")
    schema = record.get("schema")
    if schema not in READABLE_SCHEMAS:
        raise ObjectSetError(f"{d / OBJECT_JSON}: schema {schema} is not supported (this clon reads schemas "
                             f"{', '.join(map(str, READABLE_SCHEMAS))}); re-run `clon onboard ... --out {set_dir}`")
    templates = _read_legacy_templates(d) if schema == 1 else read_templates(d)
    with funnel_errors(f"{d}: could not read object {obj_id}", ObjectSetError):  # safetensors' own error types
        pts = load_file(str(d / POINTS_FILE))["points_mm"]
    mem = _read_json(d / MEMORY_FILE)
    if not isinstance(mem, dict):
        raise ObjectSetError(f"{d / MEMORY_FILE}: malformed linguistic memory (expected a JSON object)")
    try:
        memory = LinguisticMemory(**mem)
    except TypeError as exc:
        raise ObjectSetError(f"{d / MEMORY_FILE}: malformed linguistic memory ({exc})") from exc
    return OnboardedObject(info=_info_from_json(record, d / OBJECT_JSON), templates=templates, memory=memory,
                           model_points_mm=pts, e_app=float(record.get("e_app", float("nan"))))


def load_object_set(path: str | Path) -> ObjectSetMemory:
    """Read a finished onboarded object set (``clon onboard --out``) into an :class:`ObjectSetMemory`."""
    path = Path(path)
    manifest = read_manifest(path)
    try:
        ids = [int(o["obj_id"]) for o in manifest.get("objects", [])]
        e_app, g_dis = float(manifest["e_app"]), float(manifest["g_dis"])
        generic = tuple(str(p) for p in manifest.get("generic_prompts", GENERIC_PROMPTS))
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise ObjectSetError(f"{path / MANIFEST}: malformed ({exception_reason(exc)}); expected objects [{{obj_id}}], "
                             "e_app, g_dis, generic_prompts") from None
    objects = [load_object(path, i) for i in ids]
    if not objects:
        raise ObjectSetError(f"{path / MANIFEST}: lists no objects")
    return ObjectSetMemory(objects=objects, e_app=e_app, g_dis=g_dis,
                           metadata=manifest.get("metadata"), generic_prompts=generic,
                           clon_version=str(manifest.get("clon_version", "")), schema=int(manifest["schema"]))


# ----------------------------------------------------------------------------------------------
# The set as a whole: its statistics, its objects, and editing it one object at a time


MODELS_DIR = "models"  # the set's BOP models folder
MODELS_INFO = "models_info.json"
_MANIFEST_KEYS = ("format", "schema", "clon_version", "metadata", "generic_prompts", "e_app", "g_dis", "n_templates",
                  "objects")


def set_statistics(objects: list[OnboardedObject]) -> tuple[float, float]:
    """(e_app, g_dis) of a set (paper Sec. 3.1): e_app the mean of the objects' own e_app (every object has the
    same N_T views, so this is the mean over all views), g_dis from their centre-aligned boxes. The one place
    both are computed, so a fresh onboarding and an edited set give the same numbers for the same objects."""
    g = cue_weights.g_dis(np.stack([np.asarray(o.info.bbox_size_mm, np.float64) for o in objects]))
    return float(np.mean([o.e_app for o in objects])), float(g)


def read_object_summary(set_dir: str | Path, obj_id: int) -> OnboardedObject:
    """One finished object without its templates and model points (info, linguistic memory, e_app)."""
    d = Path(set_dir) / object_dir_name(obj_id)
    record = read_object_record(set_dir, obj_id)
    if record is None:
        raise ObjectSetError(f"{d}: object {obj_id} is missing or incomplete; re-run `clon onboard` on this set")
    mem = _read_json(d / MEMORY_FILE)
    try:
        memory = LinguisticMemory(**mem)
        e_app = float(record["e_app"])
    except (TypeError, KeyError, ValueError) as exc:
        raise ObjectSetError(f"{d}: malformed {MEMORY_FILE} or {OBJECT_JSON} ({exception_reason(exc)})") from None
    return OnboardedObject(info=_info_from_json(record, d / OBJECT_JSON), templates=None, memory=memory,
                           model_points_mm=None, e_app=e_app)


def finished_records(set_dir: str | Path) -> list[dict]:
    """``object.json`` of every complete ``obj_XXXXXX`` folder, by id (an unfinished set's objects)."""
    out = []
    set_dir = Path(set_dir)
    if not set_dir.is_dir():
        return out
    for p in sorted(set_dir.iterdir()):
        if p.is_dir() and p.name.startswith("obj_") and p.name[4:].isdigit() and len(p.name) == 10:
            record = read_object_record(set_dir, int(p.name[4:]))
            if record is not None and record.get("obj_id") == int(p.name[4:]):
                out.append(record)
    return out


def existing_objects(set_dir: str | Path) -> list[dict]:
    """The objects a set holds: its manifest's when it is finished, else every complete object folder
    (an interrupted run). Each: ``{obj_id, name, ...}`` (the object's ``object.json`` where it has one)."""
    set_dir = Path(set_dir)
    if not (set_dir / MANIFEST).is_file():
        return finished_records(set_dir)
    manifest = read_manifest(set_dir)
    out = []
    for o in manifest.get("objects", []):
        try:
            oid = int(o["obj_id"])
        except (KeyError, TypeError, ValueError):
            raise ObjectSetError(f"{set_dir / MANIFEST}: malformed object entry {o!r:.80}; expected {{obj_id, name}}") from None
        out.append(read_object_record(set_dir, oid) or {"obj_id": oid, "name": str(o.get("name", ""))})
    return out


def describe_objects(records: list[dict]) -> str:
    """``1 'duck', 2 'mug'`` for one-line messages (names made printable)."""
    return ", ".join(f"{int(r['obj_id'])} '{printable(r.get('name', ''), limit=40)}'" for r in records)


def find_object(set_dir: str | Path, records: list[dict], key: str | int) -> dict:
    """The object named ``key`` or with id ``key``; a clear error when none or several match."""
    text = str(key).strip()
    if text.isdigit():
        hits = [r for r in records if int(r["obj_id"]) == int(text)]
    else:
        hits = [r for r in records if r.get("name") == text]
    if not hits:
        raise ObjectSetError(f"{set_dir}: no object '{printable(text, limit=60)}' in the set; it holds "
                             f"{describe_objects(records) or 'no objects'} (give a name or an id)")
    if len(hits) > 1:
        raise ObjectSetError(f"{set_dir}: {len(hits)} objects are named '{printable(text, limit=60)}' "
                             f"({describe_objects(hits)}); give the id instead")
    return hits[0]


def list_objects(set_dir: str | Path) -> list[dict]:
    """One row per object of a finished set: obj_id, name, memory_source, n_views, e_app."""
    set_dir = Path(set_dir)
    read_manifest(set_dir)
    rows = []
    for r in existing_objects(set_dir):
        if "fingerprint" not in r:  # listed by the manifest but its folder is incomplete
            raise ObjectSetError(f"{set_dir / object_dir_name(r['obj_id'])}: object {r['obj_id']} is missing or "
                                 "incomplete; re-run `clon onboard` on this set")
        s = read_object_summary(set_dir, int(r["obj_id"]))
        rows.append({"obj_id": s.info.obj_id, "name": s.info.name, "memory_source": s.memory.source,
                     "n_views": int(r.get("n_views", 0)), "e_app": s.e_app})
    return rows


def read_models_info(set_dir: str | Path) -> dict[str, dict]:
    """The set's ``models/models_info.json`` keyed as written (``"1"``), or {} when the set has none."""
    path = Path(set_dir) / MODELS_DIR / MODELS_INFO
    if not path.is_file():
        return {}
    raw = _read_json(path)
    with funnel_errors(f"{path}: malformed models info", ObjectSetError):
        bop_dataset.parse_models_info(raw, path)
    return dict(raw)


def write_models_info(models_dir: str | Path, info: dict[str, dict], keep_ply: set[int]) -> Path:
    """Write a models folder's ``models_info.json`` (ids in order) and delete every ``obj_XXXXXX.ply`` not in
    ``keep_ply``: the set's models folder lists exactly its objects (BOP readers take every entry)."""
    mdir = Path(models_dir)
    mdir.mkdir(parents=True, exist_ok=True)
    ordered = {k: info[k] for k in sorted(info, key=int)}
    path = mdir / MODELS_INFO
    data = (json.dumps(ordered, indent=2, ensure_ascii=False) + "\n").encode()
    if not (path.is_file() and path.read_bytes() == data):  # unchanged: left as it is (same bytes, same mtime)
        write_bytes_atomic(path, data)
    for p in mdir.glob("obj_*.ply"):
        stem = p.stem[4:]
        if stem.isdigit() and int(stem) not in keep_ply:
            p.unlink()
    return path


def remove_stray_objects(set_dir: str | Path, keep: set[int]) -> list[Path]:
    """Delete ``obj_XXXXXX`` folders of objects no longer in the set (e.g. left by an interrupted edit)."""
    removed = []
    for p in Path(set_dir).iterdir():
        if p.is_dir() and p.name.startswith("obj_") and p.name[4:].isdigit() and int(p.name[4:]) not in keep:
            shutil.rmtree(p)
            removed.append(p)
    return removed


def rewrite_manifest(set_dir: str | Path, objects: list[OnboardedObject], manifest: dict) -> ObjectSetMemory:
    """The manifest of ``objects`` (by id) with the set statistics recomputed for them, the set-level fields
    (metadata tag, generic prompts, onboarding settings) kept from ``manifest``."""
    objects = sorted(objects, key=lambda o: o.info.obj_id)
    e, g = set_statistics(objects)
    memory = ObjectSetMemory(objects=objects, e_app=e, g_dis=g, metadata=manifest.get("metadata"),
                             generic_prompts=tuple(manifest.get("generic_prompts", GENERIC_PROMPTS)),
                             clon_version=__version__)
    write_manifest(set_dir, memory, extra={k: v for k, v in manifest.items() if k not in _MANIFEST_KEYS})
    return memory


def remove_object(set_dir: str | Path, key: str | int) -> tuple[dict, ObjectSetMemory]:
    """Remove one object (by name or id) from a finished set; returns its record and the new set summary.

    The other objects keep their ids and files; e_app and g_dis are recomputed for the remaining objects
    (what a fresh onboarding of them gives). Order: the models folder entry first, then the manifest, then
    the object's folder, so an interrupted removal either re-runs or leaves only an unlisted folder behind.
    """
    set_dir = Path(set_dir)
    manifest = read_manifest(set_dir)
    records = existing_objects(set_dir)
    target = find_object(set_dir, records, key)
    oid = int(target["obj_id"])
    if len(records) == 1:
        raise ObjectSetError(f"{set_dir}: object {oid} '{printable(target.get('name', ''), limit=40)}' is the set's "
                             "only object; a set needs at least one (onboard another with --add first)")
    remaining = [read_object_summary(set_dir, int(r["obj_id"])) for r in records if int(r["obj_id"]) != oid]
    info = read_models_info(set_dir)
    if info or (set_dir / MODELS_DIR).is_dir():
        info.pop(str(oid), None)
        write_models_info(set_dir / MODELS_DIR, info, keep_ply={int(k) for k in info})
    memory = rewrite_manifest(set_dir, remaining, manifest)
    remove_stray_objects(set_dir, keep={o.info.obj_id for o in remaining})
    return target, memory
