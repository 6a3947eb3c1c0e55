"""Mesh loading for onboarding: a BOP ``models/`` folder or mesh files -> validated, vertex-coloured meshes in mm.

Every mesh leaves here in millimetres with per-vertex colours: textures are baked into vertex
colours after subdividing the mesh finely enough that the texture survives (the renderer, the HSV
entropy and the PLY writer then need no texture support). Model frames are kept as given (BOP poses
refer to them); the template cameras look at the 3D box centre instead of assuming it is the origin.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clon.artifacts import object_set as osf
from clon.artifacts.object_set import ObjectInfo
from clon.errors import ClonError
from clon.fileio import write_bytes_atomic

UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf")
DEFAULT_COLOUR = (180, 180, 180, 255)  # meshes without any colour information render light grey
BAKE_MAX_FACES = 150_000
BAKE_EDGE_PER_DIAMETER = 1.0 / 100.0  # subdivide textured meshes until the mean edge <= diameter/100
PLAUSIBLE_DIAMETER_MM = (1.0, 5000.0)  # 1 mm - 5 m: outside it the --units are almost surely wrong
TYPICAL_DIAMETER_MM = 100.0  # the --units hint picks the unit that lands nearest this (tabletop objects)


class ObjectInputError(ClonError):
    """A models folder, models_info.json or mesh file is missing, malformed or degenerate."""


class MeshScaleError(ObjectInputError):
    """An object's diameter is outside 1 mm - 5 m: the mesh's units were almost surely given wrongly."""


def check_scale(info: ObjectInfo, source: Path, units: str) -> None:
    """Refuse an implausible ``info.diameter_mm``, naming the size found and the ``--units`` to pass.

    Onboarding a mesh read in the wrong units would not fail later: it renders templates of a 0.1 mm or a
    100 m object, whose cue statistics and model points then silently mean nothing."""
    lo, hi = PLAUSIBLE_DIAMETER_MM
    d = float(info.diameter_mm)
    if lo <= d <= hi:
        return
    raw = d / units_scale(units)
    cands = [(abs(math.log10(raw * f / TYPICAL_DIAMETER_MM)), u, raw * f) for u, f in UNITS_TO_MM.items()
             if u != units and lo <= raw * f <= hi]
    if cands:
        _, u, du = min(cands)
        hint = f"if the mesh is in {u}, pass --units {u} (diameter {du:g} mm)"
    else:
        hint = f"rescale the mesh, or pass the --units it is in ({'|'.join(UNITS_TO_MM)})"
    raise MeshScaleError(f"object {info.obj_id} '{info.name}' ({source}): diameter {d:g} mm with --units {units} is "
                         f"outside the plausible {lo:g} mm - {hi / 1000:g} m, so its units are almost surely wrong; {hint}")


@dataclass
class ObjectModel:
    """One input object, ready to render: mesh in mm with vertex colours, plus its BOP info."""

    info: ObjectInfo
    mesh: object  # trimesh.Trimesh, millimetres, ColorVisuals
    source: Path
    units: str
    bop_entry: dict | None = None  # its models_info.json entry verbatim, for a BOP models folder input


def units_scale(units: str) -> float:
    try:
        return UNITS_TO_MM[units]
    except KeyError:
        raise ObjectInputError(f"unknown units '{units}': expected one of {', '.join(UNITS_TO_MM)}") from None


def _bake_texture(geom, target_edge: float):
    """TextureVisuals -> ColorVisuals: subdivide (UVs interpolated) until edges are short, then sample."""
    import trimesh
    from trimesh.visual.color import uv_to_color

    uv = getattr(geom.visual, "uv", None)
    material = getattr(geom.visual, "material", None)
    image = None
    if material is not None:
        image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
    if uv is None or image is None or len(uv) != len(geom.vertices):
        colour = DEFAULT_COLOUR
        if material is not None:
            mc = getattr(material, "main_color", None)
            if mc is not None:
                colour = tuple(int(c) for c in np.asarray(mc).ravel()[:4])
        return trimesh.Trimesh(geom.vertices, geom.faces, vertex_colors=np.tile(colour, (len(geom.vertices), 1)),
                               process=False)
    v, f, uv = np.asarray(geom.vertices, float), np.asarray(geom.faces), np.asarray(uv, float)
    while True:
        edges = v[f[:, [1, 2, 0]]] - v[f]
        mean_edge = float(np.linalg.norm(edges, axis=2).mean())
        if mean_edge <= target_edge or len(f) * 4 > BAKE_MAX_FACES:
            break
        v, f, attrs = _subdivide(v, f, uv)
        uv = attrs
    colours = uv_to_color(uv, image)
    return trimesh.Trimesh(v, f, vertex_colors=colours, process=False)


def _subdivide(v, f, uv):
    from trimesh import remesh

    nv, nf, attrs = remesh.subdivide(v, f, vertex_attributes={"uv": uv})
    return nv, nf, attrs["uv"]


def _to_colour_mesh(geom, target_edge: float):
    import trimesh

    visual = geom.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        return _bake_texture(geom, target_edge)
    if visual.kind == "vertex":
        return trimesh.Trimesh(geom.vertices, geom.faces, vertex_colors=visual.vertex_colors, process=False)
    if visual.kind == "face":
        # unmerge vertices so each face keeps its own colour
        v = np.asarray(geom.vertices)[geom.faces].reshape(-1, 3)
        f = np.arange(len(v)).reshape(-1, 3)
        vc = np.repeat(np.asarray(visual.face_colors), 3, axis=0)
        return trimesh.Trimesh(v, f, vertex_colors=vc, process=False)
    return trimesh.Trimesh(geom.vertices, geom.faces, vertex_colors=np.tile(DEFAULT_COLOUR, (len(geom.vertices), 1)),
                           process=False)


def load_mesh_mm(path: Path, units: str = "mm", colour: tuple | None = None):
    """Load a PLY/OBJ/GLB as one vertex-coloured trimesh in mm; validates finiteness and volume.

    ``colour`` (RGB(A) 0-255) replaces the colour of meshes that carry none (e.g. a URDF's rgba).
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ObjectInputError(f"mesh file not found: {path}")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ObjectInputError(f"unsupported mesh format '{path.suffix}' for {path}: expected one of {', '.join(MESH_SUFFIXES)}")
    scale = units_scale(units)
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:
        raise ObjectInputError(f"could not read mesh {path}: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
    elif isinstance(loaded, trimesh.Trimesh):
        geoms = [loaded]
    else:
        geoms = []
    geoms = [g for g in geoms if len(g.faces) > 0]
    if not geoms:
        raise ObjectInputError(f"mesh {path} has no triangles (point clouds and empty files cannot be rendered)")
    for g in geoms:
        if not np.all(np.isfinite(np.asarray(g.vertices))):
            raise ObjectInputError(f"mesh {path} has non-finite vertex coordinates (NaN/inf)")
    extent = np.ptp(np.concatenate([np.asarray(g.vertices) for g in geoms]), axis=0) * scale
    diameter_guess = float(np.linalg.norm(extent))
    parts = []
    for g in geoms:
        no_colour = colour is not None and not _has_colour(g)
        m = _to_colour_mesh(g, target_edge=BAKE_EDGE_PER_DIAMETER * diameter_guess / scale)
        if no_colour:
            m.visual.vertex_colors = np.tile(_rgba(colour), (len(m.vertices), 1))
        parts.append(m)
    mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    mesh.apply_scale(scale)
    _validate_geometry(mesh, path)
    return mesh


def _rgba(colour) -> np.ndarray:
    c = np.asarray(colour, dtype=float).ravel()
    if c.max() <= 1.0:
        c = c * 255.0
    if c.size == 3:
        c = np.append(c, 255.0)
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


def _has_colour(geom) -> bool:
    import trimesh

    v = geom.visual
    if isinstance(v, trimesh.visual.TextureVisuals):
        mat = getattr(v, "material", None)
        img = getattr(mat, "image", None) if mat is not None else None
        return img is not None and getattr(v, "uv", None) is not None
    return v.kind in ("vertex", "face")


def _validate_geometry(mesh, path: Path) -> None:
    extent = np.ptp(np.asarray(mesh.vertices), axis=0)
    if not np.all(np.isfinite(extent)):
        raise ObjectInputError(f"mesh {path} has non-finite vertex coordinates (NaN/inf)")
    if np.any(extent <= 1e-9) or float(mesh.area) <= 0:
        axes = "xyz"[int(np.argmin(extent))]
        raise ObjectInputError(f"mesh {path} has zero volume: its extent along {axes} is {extent.min():.3g} mm "
                               "(a flat or collapsed mesh cannot be onboarded)")


def mesh_diameter(vertices: np.ndarray, n_directions: int = 512) -> float:
    """Largest distance between two vertices.

    The diameter is realised by two extreme points, so only the extremes along ``n_directions``
    Fibonacci-sphere directions are compared pairwise (no scipy/qhull needed). With 512 directions the
    result is within ~0.1 % of the exact value and never above it.
    """
    pts = np.unique(np.asarray(vertices, dtype=np.float64), axis=0)
    if len(pts) <= 2048:
        cand = pts
    else:
        k = np.arange(n_directions) + 0.5
        phi = np.arccos(1 - 2 * k / n_directions)
        theta = np.pi * (1 + 5 ** 0.5) * k
        dirs = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
        proj = pts @ dirs.T
        cand = pts[np.unique(np.concatenate([proj.argmax(axis=0), proj.argmin(axis=0)]))]
    d = np.linalg.norm(cand[:, None, :] - cand[None, :, :], axis=2)
    return float(d.max())


def info_from_mesh(obj_id: int, name: str, mesh) -> ObjectInfo:
    b = np.asarray(mesh.bounds, dtype=np.float64)
    return ObjectInfo(obj_id=obj_id, name=name, diameter_mm=mesh_diameter(mesh.vertices),
                      bbox_min_mm=b[0].copy(), bbox_size_mm=(b[1] - b[0]).copy())


def _read_models_info(folder: Path) -> dict:
    path = folder / "models_info.json"
    if not path.is_file():
        raise ObjectInputError(f"{folder} is not a BOP models folder: {path.name} is missing")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ObjectInputError(f"could not parse {path}: {exc}") from exc
    if not isinstance(data, dict) or not data:
        raise ObjectInputError(f"{path}: expected an object {{\"<obj_id>\": {{\"diameter\": ...}}}}, got {type(data).__name__}")
    return data


def load_bop_models(folder: Path, units: str = "mm", names: list[str] | None = None) -> list[ObjectModel]:
    """A BOP ``models/`` folder: ``obj_XXXXXX.ply`` + ``models_info.json`` (diameter required)."""
    folder = Path(folder)
    info = _read_models_info(folder)
    scale = units_scale(units)
    models = []
    keys = sorted(info, key=lambda k: int(k) if str(k).lstrip("-").isdigit() else math.inf)
    if names is not None and len(names) != len(keys):
        raise ObjectInputError(f"--names gives {len(names)} names but {folder / 'models_info.json'} lists {len(keys)} objects")
    for i, key in enumerate(keys):
        try:
            obj_id = int(key)
        except ValueError:
            raise ObjectInputError(f"{folder / 'models_info.json'}: object key '{key}' is not an integer obj_id") from None
        entry = info[key]
        if not isinstance(entry, dict) or "diameter" not in entry:
            raise ObjectInputError(f"{folder / 'models_info.json'}: object {obj_id} has no 'diameter' (mm) field")
        diameter = float(entry["diameter"]) * scale
        if not (math.isfinite(diameter) and diameter > 0):
            raise ObjectInputError(f"{folder / 'models_info.json'}: object {obj_id} diameter must be > 0, got {entry['diameter']}")
        ply = folder / f"obj_{obj_id:06d}.ply"
        mesh = load_mesh_mm(ply, units)
        b = np.asarray(mesh.bounds, dtype=np.float64)
        if all(k in entry for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")):
            bmin = np.array([entry["min_x"], entry["min_y"], entry["min_z"]], float) * scale
            bsize = np.array([entry["size_x"], entry["size_y"], entry["size_z"]], float) * scale
        else:
            bmin, bsize = b[0], b[1] - b[0]
        name = names[i] if names else str(entry.get("name") or f"obj_{obj_id:06d}")
        models.append(ObjectModel(ObjectInfo(obj_id, name, diameter, bmin, bsize), mesh, ply, units, dict(entry)))
        check_scale(models[-1].info, ply, units)
    return models


def load_mesh_files(paths: list[Path], units: str = "mm", names: list[str] | None = None,
                    first_id: int = 1) -> list[ObjectModel]:
    """Loose mesh files: ids 1..N in the given order, names from ``names`` or the file stems."""
    if names is not None and len(names) != len(paths):
        raise ObjectInputError(f"--names gives {len(names)} names for {len(paths)} mesh files")
    models = []
    for i, p in enumerate(paths):
        mesh = load_mesh_mm(Path(p), units)
        name = names[i] if names else Path(p).stem
        models.append(ObjectModel(info_from_mesh(first_id + i, name, mesh), mesh, Path(p), units))
        check_scale(models[-1].info, Path(p), units)
    return models


def load_object_inputs(inputs: list[str | Path], units: str = "mm", names: list[str] | None = None) -> list[ObjectModel]:
    """One BOP models folder, or one or more mesh files."""
    if not inputs:
        raise ObjectInputError("no object models given: pass a BOP models/ folder or mesh files")
    paths = [Path(p) for p in inputs]
    dirs = [p for p in paths if p.is_dir()]
    if dirs:
        if len(paths) != 1:
            raise ObjectInputError(f"give either one BOP models folder or mesh files, not both: {', '.join(map(str, paths))}")
        return load_bop_models(dirs[0], units, names)
    return load_mesh_files(paths, units, names)


# ----------------------------------------------------------------------------------------------
# The set's BOP models folder: one writer for every input kind (mesh files, a BOP folder, the sample)

SYMMETRY_KEYS = ("symmetries_discrete", "symmetries_continuous")


def _scaled_symmetries(entry: dict, scale: float) -> dict:
    """BOP symmetries with their lengths in mm: discrete 4x4 row-major transforms (translation in the last
    column), continuous ``{"axis", "offset"}`` (offset a point in model units); axes and rotations unitless."""
    out = {}
    if "symmetries_discrete" in entry:
        mats = []
        for t in entry["symmetries_discrete"]:
            m = np.asarray(t, np.float64).reshape(4, 4).copy()
            m[:3, 3] *= scale
            mats.append([float(x) for x in m.reshape(-1)])
        out["symmetries_discrete"] = mats
    if "symmetries_continuous" in entry:
        out["symmetries_continuous"] = [{**s, "offset": [float(x) * scale for x in s.get("offset", [0, 0, 0])]}
                                        for s in entry["symmetries_continuous"]]
    return out


def models_info_entry(model: ObjectModel) -> dict:
    """The object's BOP ``models_info.json`` entry in mm: a BOP input's own entry unchanged (symmetries
    included), else diameter, min_* and size_* from the mesh as onboarded (symmetries unknown: none written)."""
    if model.bop_entry is not None and model.units == "mm":
        return dict(model.bop_entry)
    i = model.info
    entry = {"diameter": round(float(i.diameter_mm), 6),
             "min_x": float(i.bbox_min_mm[0]), "min_y": float(i.bbox_min_mm[1]), "min_z": float(i.bbox_min_mm[2]),
             "size_x": float(i.bbox_size_mm[0]), "size_y": float(i.bbox_size_mm[1]), "size_z": float(i.bbox_size_mm[2])}
    if model.bop_entry is not None:
        with_units = {k: v for k, v in model.bop_entry.items() if k not in entry and k not in SYMMETRY_KEYS}
        return {**entry, **_scaled_symmetries(model.bop_entry, units_scale(model.units)), **with_units}
    return {**entry, "name": i.name}


def model_ply_bytes(model: ObjectModel) -> bytes:
    """The mesh as onboarded (mm, vertex colours: textures baked, a colourless mesh in the grey it was
    rendered in) as a binary PLY."""
    try:
        return model.mesh.export(file_type="ply", encoding="binary")
    except Exception as exc:  # trimesh raises assorted types on meshes it cannot serialise
        raise ObjectInputError(f"object {model.info.obj_id} ({model.source}): could not write its PLY: {exc}") from exc


def write_models_folder(models_dir: str | Path, models: list[ObjectModel], kept: dict[str, dict] | None = None) -> Path:
    """Write a BOP models folder: ``obj_XXXXXX.ply`` (mm) + ``models_info.json`` for ``models``, plus the
    ``kept`` entries (id -> entry) of objects already there, whose files are left untouched. PLYs of any
    other id are deleted; a file whose bytes would not change is not rewritten."""
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    info = dict(kept or {})
    for m in models:
        oid = int(m.info.obj_id)
        ply = models_dir / f"obj_{oid:06d}.ply"
        data = model_ply_bytes(m)
        if not (ply.is_file() and ply.read_bytes() == data):
            write_bytes_atomic(ply, data)
        info[str(oid)] = models_info_entry(m)
    osf.write_models_info(models_dir, info, keep_ply={int(k) for k in info})
    return models_dir
