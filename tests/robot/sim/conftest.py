"""An onboarded object set's BOP ``models/`` folder (PLY in mm + models_info.json) for the MuJoCo scene tests."""

import json

import numpy as np
import pytest


def prism(polygon_mm, height_mm: float):
    """A closed prism over a star-shaped polygon (counter-clockwise, seen from +z), centred on its box."""
    p = np.asarray(polygon_mm, float)
    n = len(p)
    v = np.vstack([np.c_[p, np.zeros(n)], np.c_[p, np.full(n, height_mm)]])
    faces = [[0, i + 1, i] for i in range(1, n - 1)] + [[n, n + i, n + i + 1] for i in range(1, n - 1)]
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, n + j], [i, n + j, n + i]]
    v -= (v.min(0) + v.max(0)) / 2
    return v, np.asarray(faces)


def box_polygon(x_mm: float, y_mm: float):
    return [(0, 0), (x_mm, 0), (x_mm, y_mm), (0, y_mm)]


def l_polygon(arm_mm: float, bar_mm: float):
    """An L: two ``arm_mm`` long bars ``bar_mm`` wide at a right angle (concave at its inner corner)."""
    a, t = arm_mm, bar_mm
    return [(0, 0), (a, 0), (a, t), (t, t), (t, a), (0, a)]


def write_set(set_dir, shapes: dict) -> dict:
    """``SET/models/obj_XXXXXX.ply`` + ``models_info.json`` (with names) for {name: (polygon mm, height mm)}."""
    import trimesh

    models = set_dir / "models"
    models.mkdir(parents=True)
    info = {}
    for i, (name, (polygon, height)) in enumerate(shapes.items(), start=1):
        v, f = prism(polygon, height)
        mesh = trimesh.Trimesh(v, f, process=False)
        mesh.export(models / f"obj_{i:06d}.ply")
        lo, size = v.min(0), v.max(0) - v.min(0)
        info[str(i)] = {"diameter": float(np.linalg.norm(size)), "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                        "size_x": size[0], "size_y": size[1], "size_z": size[2], "name": name}
    (models / "models_info.json").write_text(json.dumps(info))
    return info


@pytest.fixture
def object_set(tmp_path):
    """A set of a 60 x 36 x 30 mm brick and a concave L (70 mm arms, 22 mm bars, 30 mm tall)."""
    set_dir = tmp_path / "set"
    write_set(set_dir, {"brick": (box_polygon(60.0, 36.0), 30.0), "ell": (l_polygon(70.0, 22.0), 30.0)})
    return set_dir
