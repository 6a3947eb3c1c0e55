"""Object-set input: BOP folders, mesh files, units, validation errors, and the pybullet sample set."""

import json
import re

import numpy as np
import pytest
import trimesh

from clon.errors import ClonError
from clon.onboarding import meshes as O
from clon.onboarding.sample_set import PYBULLET_OBJECTS, read_urdf_visual, pybullet_data_dir, write_pybullet_sample


def _write_box_ply(path, extents=(0.02, 0.03, 0.04), colour=(10, 200, 30, 255)):
    m = trimesh.creation.box(extents=extents)
    m.visual.vertex_colors = np.tile(colour, (len(m.vertices), 1))
    path.write_bytes(m.export(file_type="ply"))
    return m


def _bop_folder(tmp_path, info):
    folder = tmp_path / "models"
    folder.mkdir()
    _write_box_ply(folder / "obj_000001.ply", extents=(20, 30, 40))
    (folder / "models_info.json").write_text(json.dumps(info))
    return folder


def test_mesh_file_units_colour_and_info(tmp_path):
    p = tmp_path / "box.ply"
    _write_box_ply(p)
    (m,) = O.load_object_inputs([p], units="m")
    assert m.info.obj_id == 1 and m.info.name == "box"
    assert m.info.bbox_size_mm == pytest.approx([20, 30, 40])
    assert m.info.diameter_mm == pytest.approx(np.linalg.norm([20, 30, 40]))
    assert m.mesh.visual.vertex_colors[0, :3].tolist() == [10, 200, 30]
    (cm,) = O.load_mesh_files([p], units="m", names=["thing"])
    assert cm.info.name == "thing" and cm.info.bbox_size_mm == pytest.approx([20, 30, 40])


@pytest.mark.parametrize("units, size, hint", [("cm", "0.538516 mm", "pass --units m (diameter 53.8516 mm)"),
                                               ("mm", "0.0538516 mm", "pass --units m (diameter 53.8516 mm)")])
def test_mesh_in_the_wrong_units_is_refused_naming_size_and_units(tmp_path, units, size, hint):
    """A 0.05 mm object is not onboarded with a warning: the error names the size found and the flag."""
    p = tmp_path / "box.ply"
    _write_box_ply(p)  # 2 x 3 x 4 cm, written in metres
    with pytest.raises(O.MeshScaleError, match=rf"object 1 'box' .*: diameter {size} with --units {units} is outside "
                                               rf"the plausible 1 mm - 5 m.*{re.escape(hint)}"):
        O.load_mesh_files([p], units=units)
    assert issubclass(O.MeshScaleError, O.ObjectInputError)


def test_bop_models_folder_in_the_wrong_units_is_refused(tmp_path):
    folder = _bop_folder(tmp_path, {"1": {"diameter": 53.85}})
    with pytest.raises(O.MeshScaleError, match="diameter 53850 mm with --units m .* pass --units mm"):
        O.load_object_inputs([folder], units="m")


def test_bop_folder_reads_models_info(tmp_path):
    folder = _bop_folder(tmp_path, {"1": {"diameter": 53.85, "min_x": -10, "min_y": -15, "min_z": -20,
                                          "size_x": 20, "size_y": 30, "size_z": 40}})
    (m,) = O.load_object_inputs([folder])
    assert m.info.diameter_mm == 53.85 and m.info.name == "obj_000001"
    assert m.info.bbox_min_mm == pytest.approx([-10, -15, -20])


@pytest.mark.parametrize("info, match", [
    ({"1": {"min_x": 0}}, "no 'diameter'"),
    ({"1": {"diameter": -3}}, "diameter must be > 0"),
    ({"2": {"diameter": 5}}, "obj_000002.ply"),
    ({"x": {"diameter": 5}}, "not an integer"),
])
def test_bop_folder_errors_name_the_problem(tmp_path, info, match):
    folder = _bop_folder(tmp_path, info)
    with pytest.raises(O.ObjectInputError, match=match):
        O.load_object_inputs([folder])


def test_missing_models_info(tmp_path):
    (tmp_path / "m").mkdir()
    with pytest.raises(O.ObjectInputError, match="models_info.json is missing"):
        O.load_object_inputs([tmp_path / "m"])


def test_bad_mesh_files(tmp_path):
    with pytest.raises(O.ObjectInputError, match="not found"):
        O.load_mesh_mm(tmp_path / "missing.ply")
    stl = tmp_path / "a.stl"
    stl.write_text("solid a\nendsolid a\n")
    with pytest.raises(O.ObjectInputError, match="unsupported mesh format '.stl'"):
        O.load_mesh_mm(stl)
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    with pytest.raises(O.ObjectInputError, match="zero volume.*along z"):
        O.load_mesh_mm(flat)
    nan = tmp_path / "nan.obj"
    nan.write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 2 4\n")
    with pytest.raises(O.ObjectInputError, match="non-finite"):
        O.load_mesh_mm(nan)
    empty = tmp_path / "empty.obj"
    empty.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(O.ObjectInputError, match="no triangles"):
        O.load_mesh_mm(empty)
    with pytest.raises(O.ObjectInputError, match="unknown units 'inch'"):
        O.units_scale("inch")
    assert issubclass(O.ObjectInputError, ClonError)


def test_textured_obj_is_baked_into_vertex_colours(tmp_path):
    # a 2x1 texture (left red, right blue) on a quad-ish box face: colours must follow the UVs
    from PIL import Image

    Image.fromarray(np.array([[[255, 0, 0], [0, 0, 255]]], np.uint8)).save(tmp_path / "tex.png")
    (tmp_path / "t.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd tex.png\n")
    (tmp_path / "t.obj").write_text(
        "mtllib t.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\n"
        "vt 0 0.5\nvt 1 0.5\nvt 1 0.5\nvt 0 0.5\nvt 0.5 0.5\nusemtl m\n"
        "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\nf 1/1 2/2 5/5\nf 2/2 3/3 5/5\nf 3/3 4/4 5/5\nf 4/4 1/1 5/5\n")
    mesh = O.load_mesh_mm(tmp_path / "t.obj", units="m")
    vc = mesh.visual.vertex_colors[:, :3].astype(int)
    left = mesh.vertices[:, 0] < 250  # u < 0.25 -> red texel
    right = mesh.vertices[:, 0] > 750
    assert (vc[left & (mesh.vertices[:, 2] < 1)][:, 0] > 200).all()
    assert (vc[right & (mesh.vertices[:, 2] < 1)][:, 2] > 200).all()
    assert len(mesh.faces) > 6  # subdivided so the texture survives


def test_diameter_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3)) * [30, 10, 5]
    brute = max(np.linalg.norm(pts[i] - pts, axis=1).max() for i in range(len(pts)))
    est = O.mesh_diameter(pts)
    assert est <= brute + 1e-9 and est == pytest.approx(brute, rel=2e-3)


def test_urdf_scale_and_sample_set(tmp_path):
    vis = read_urdf_visual(pybullet_data_dir() / "jenga/jenga.urdf")
    assert vis["scale"].tolist() == [0.15, 0.05, 0.03]
    out = write_pybullet_sample(tmp_path / "models", names=["jenga", "lego"])
    info = json.loads((out / "models_info.json").read_text())
    assert [v["name"] for v in info.values()] == ["jenga", "lego"]
    assert [info["1"][k] for k in ("size_x", "size_y", "size_z")] == pytest.approx([150, 50, 30])
    assert info["1"]["min_x"] == pytest.approx(-75)  # centred on the 3D box (BOP convention)
    models = O.load_object_inputs([out])
    assert [m.info.name for m in models] == ["jenga", "lego"]
    jenga = models[0].mesh.visual.vertex_colors[:, :3].astype(float)
    assert jenga.std(axis=0).max() > 5  # texture baked: not a single flat colour
    lego = models[1].mesh.visual.vertex_colors[:, :3]
    assert (lego == [255, 255, 102]).all()  # URDF rgba of an untextured mesh
    with pytest.raises(ClonError, match="unknown sample objects"):
        write_pybullet_sample(tmp_path / "x", names=["unicorn"])
    assert len(PYBULLET_OBJECTS) == 5


def test_models_info_entry_of_a_bop_input_in_other_units_is_rescaled_to_mm():
    """A BOP folder given with --units cm: lengths (diameter, box, symmetry translations and offsets) in mm."""
    from pathlib import Path

    from clon.onboarding.meshes import ObjectModel, models_info_entry

    mesh = trimesh.creation.box(extents=(40, 30, 20))  # already in mm, as the loader leaves it
    info = O.info_from_mesh(3, "brick", mesh)
    flip = [-1.0, 0, 0, 0.5, 0, -1.0, 0, 0.25, 0, 0, 1.0, 0, 0, 0, 0, 1.0]
    entry = {"diameter": 5.4, "symmetries_discrete": [flip],
             "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0.1, 0, 0]}], "name": "brick"}
    as_mm = models_info_entry(ObjectModel(info, mesh, Path("obj_000003.ply"), "mm", entry))
    assert as_mm == entry  # mm input: carried over unchanged
    e = models_info_entry(ObjectModel(info, mesh, Path("obj_000003.ply"), "cm", entry))
    assert e["diameter"] == pytest.approx(info.diameter_mm) and e["size_x"] == pytest.approx(40)
    assert np.asarray(e["symmetries_discrete"][0]).reshape(4, 4)[:3, 3] == pytest.approx([5.0, 2.5, 0.0])
    assert np.asarray(e["symmetries_discrete"][0]).reshape(4, 4)[:3, :3] == pytest.approx(np.diag([-1, -1, 1]))
    assert e["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [1.0, 0.0, 0.0]}] and e["name"] == "brick"
