"""The embedded sample object set: meshes shipped in the ``pybullet_data`` wheel -> a BOP models folder.

Each object is read through its URDF (mesh file, per-axis scale, visual origin, rgba colour), so the
units and look match what pybullet shows. Output follows BOP: ``obj_XXXXXX.ply`` in mm with vertex
colours (textures baked), origin at the 3D box centre, ``models_info.json`` with diameter, min_* and
size_* (plus a ``name`` field, which BOP readers ignore), written by the same writer as every onboarded
set's ``models/`` folder (:func:`clon.onboarding.meshes.write_models_folder`).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clon.errors import ClonError
from clon.onboarding.meshes import ObjectModel, info_from_mesh, load_mesh_mm, write_models_folder


@dataclass(frozen=True)
class SampleObject:
    name: str
    urdf: str  # relative to pybullet_data


# Five small household objects: two textured (duck, jenga), three with a URDF colour only.
PYBULLET_OBJECTS = (
    SampleObject("duck", "duck_vhacd.urdf"),
    SampleObject("mug", "objects/mug.urdf"),
    SampleObject("jenga", "jenga/jenga.urdf"),
    SampleObject("lego", "lego/lego.urdf"),
    SampleObject("teddy", "teddy_vhacd.urdf"),
)


class SampleSetError(ClonError):
    """pybullet_data is missing or one of its URDFs does not look as expected."""


def pybullet_data_dir() -> Path:
    try:
        import pybullet_data
    except ImportError as exc:
        raise SampleSetError("the sample set needs the 'pybullet' wheel (pip install pybullet): " + str(exc)) from exc
    return Path(pybullet_data.getDataPath())


def _floats(text: str | None, n: int, default: float) -> np.ndarray:
    if not text:
        return np.full(n, default)
    vals = np.array([float(x) for x in text.split()])
    return vals if vals.size == n else np.full(n, float(vals[0]))


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def read_urdf_visual(urdf: Path) -> dict:
    """The first visual of a URDF: mesh path, scale [3], origin 4x4 (m), rgba or None."""
    try:
        root = ET.parse(urdf).getroot()
    except (OSError, ET.ParseError) as exc:
        raise SampleSetError(f"could not read URDF {urdf}: {exc}") from exc
    visual = root.find(".//visual")
    mesh_el = visual.find("geometry/mesh") if visual is not None else None
    if mesh_el is None or not mesh_el.get("filename"):
        raise SampleSetError(f"URDF {urdf} has no <visual><geometry><mesh filename=...>")
    origin = visual.find("origin")
    T = np.eye(4)
    if origin is not None:
        T[:3, :3] = _rpy_matrix(_floats(origin.get("rpy"), 3, 0.0))
        T[:3, 3] = _floats(origin.get("xyz"), 3, 0.0)
    colour = visual.find("material/color")
    rgba = _floats(colour.get("rgba"), 4, 1.0) if colour is not None else None
    return {"mesh": urdf.parent / mesh_el.get("filename"), "scale": _floats(mesh_el.get("scale"), 3, 1.0),
            "origin": T, "rgba": rgba}


def convert_sample(obj: SampleObject, data_dir: Path):
    """One pybullet_data object -> vertex-coloured trimesh in mm, centred on its 3D box."""
    vis = read_urdf_visual(data_dir / obj.urdf)
    # load in the file's own units (metres after the URDF scale); colour from the URDF if untextured
    mesh = load_mesh_mm(vis["mesh"], "mm", colour=vis["rgba"])
    mesh.apply_transform(np.diag(np.append(vis["scale"], 1.0)))
    mesh.apply_transform(vis["origin"])
    mesh.apply_scale(1000.0)  # m -> mm
    mesh.apply_translation(-np.asarray(mesh.bounds).mean(axis=0))
    return mesh


def write_pybullet_sample(out_dir: Path, names: list[str] | None = None) -> Path:
    """Write the sample set as a BOP models folder at ``out_dir``; returns it. Idempotent."""
    data_dir = pybullet_data_dir()
    chosen = PYBULLET_OBJECTS if not names else tuple(o for o in PYBULLET_OBJECTS if o.name in names)
    unknown = set(names or ()) - {o.name for o in PYBULLET_OBJECTS}
    if unknown:
        raise SampleSetError(f"unknown sample objects {sorted(unknown)}: available {[o.name for o in PYBULLET_OBJECTS]}")
    models = []
    for i, obj in enumerate(chosen, start=1):
        mesh = convert_sample(obj, data_dir)
        models.append(ObjectModel(info_from_mesh(i, obj.name, mesh), mesh, data_dir / obj.urdf, "mm"))
    return write_models_folder(out_dir, models)
