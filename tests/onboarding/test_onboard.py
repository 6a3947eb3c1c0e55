"""Onboarding into an existing set (--add, --replace, refusal), `clon objects list|remove`, and the set's BOP
models folder (mesh-file input, BOP passthrough with symmetries, `clon synth --models` on it).

Tiny box meshes (8 vertices, ~1 s of rendering each); one two-object set is onboarded once per module and
copied for every test that edits it."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from clon.artifacts import object_set as osf
from clon.cli import main
from clon.onboarding.meshes import load_mesh_mm


def _ply(path, mesh, colour):
    mesh.visual.vertex_colors = np.tile(colour, (len(mesh.vertices), 1))
    path.write_bytes(mesh.export(file_type="ply"))
    return path


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    return {"a": _ply(d / "a.ply", trimesh.creation.box(extents=(40, 30, 20)), (230, 200, 20, 255)),
            "b": _ply(d / "b.ply", trimesh.creation.box(extents=(60, 20, 20)), (200, 20, 20, 255)),
            "c": _ply(d / "c.ply", trimesh.creation.box(extents=(30, 30, 30)), (20, 200, 20, 255))}


def _onboard(*args):
    return main(["onboard", *map(str, args), "--no-previews"])


@pytest.fixture(scope="module")
def base_set(tmp_path_factory, meshes):
    out = tmp_path_factory.mktemp("base") / "set"
    assert _onboard(meshes["a"], meshes["b"], "--out", out) == 0
    return out


@pytest.fixture()
def work_set(base_set, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(base_set, out)
    return out


def _digests(root: Path, ids) -> dict[str, str]:
    """sha256 of every file of objects ``ids``: their folders and their models/ PLYs."""
    files = [p for i in ids for p in sorted((root / f"obj_{i:06d}").rglob("*")) if p.is_file()]
    files += [root / "models" / f"obj_{i:06d}.ply" for i in ids]
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def test_other_objects_are_refused_naming_the_set_and_the_flags(work_set, meshes, capsys):
    before = _digests(work_set, [1, 2])
    rc = _onboard(meshes["c"], "--out", work_set)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "1 'a', 2 'b'" in err and "--add" in err and "--replace NAME" in err
    assert _digests(work_set, [1, 2]) == before and (work_set / "manifest.json").is_file()  # untouched, still finished
    # the same inputs again: the resume path, nothing re-rendered
    assert _onboard(meshes["a"], meshes["b"], "--out", work_set) == 0
    assert "0 rendered, 2 reused" in capsys.readouterr().out
    assert _digests(work_set, [1, 2]) == before


def test_add_appends_with_the_next_id_and_leaves_the_others_byte_identical(work_set, meshes, capsys):
    before = _digests(work_set, [1, 2])
    assert _onboard(meshes["c"], "--out", work_set, "--add") == 0
    assert "1 rendered, 2 reused" in capsys.readouterr().out
    m = _manifest(work_set)
    assert [(o["obj_id"], o["name"]) for o in m["objects"]] == [(1, "a"), (2, "b"), (3, "c")]
    assert _digests(work_set, [1, 2]) == before
    assert sorted(json.loads((work_set / "models" / "models_info.json").read_text())) == ["1", "2", "3"]
    mem = osf.load_object_set(work_set)
    assert (mem.e_app, mem.g_dis) == osf.set_statistics(mem.objects) and mem.g_dis != pytest.approx(0.5)
    # adding the same input again keeps it once, under its id
    assert _onboard(meshes["c"], "--out", work_set, "--add") == 0
    assert "0 rendered, 3 reused" in capsys.readouterr().out and len(_manifest(work_set)["objects"]) == 3
    # another mesh under a taken name: refused, pointing at --replace
    rc = _onboard(meshes["b"], "--names", "c", "--out", work_set, "--add")
    err = capsys.readouterr().err
    assert rc == 2 and "already holds an object named 'c' (id 3)" in err and "--replace c" in err


def test_replace_keeps_the_id_and_the_other_objects(work_set, meshes, capsys):
    before = _digests(work_set, [2])
    assert _onboard(meshes["c"], "--out", work_set, "--replace", "a") == 0
    m = _manifest(work_set)
    assert [(o["obj_id"], o["name"]) for o in m["objects"]] == [(1, "c"), (2, "b")]
    assert _digests(work_set, [2]) == before
    info = json.loads((work_set / "models" / "models_info.json").read_text())
    assert info["1"]["size_x"] == pytest.approx(30) and info["1"]["name"] == "c"
    assert _onboard(meshes["a"], "--out", work_set, "--replace", "2") == 0  # by id
    assert [(o["obj_id"], o["name"]) for o in _manifest(work_set)["objects"]] == [(1, "c"), (2, "a")]
    capsys.readouterr()
    assert _onboard(meshes["a"], meshes["b"], "--out", work_set, "--replace", "a") == 2
    assert "takes exactly one object, got 2" in capsys.readouterr().err
    assert _onboard(meshes["a"], "--out", work_set, "--replace", "nope") == 2
    assert "no object 'nope' in the set; it holds 1 'c', 2 'a'" in capsys.readouterr().err


def test_list_and_remove_match_a_fresh_onboarding_of_the_rest(work_set, meshes, tmp_path, capsys):
    assert _onboard(meshes["c"], "--out", work_set, "--add") == 0
    capsys.readouterr()
    assert main(["objects", "list", str(work_set)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and lines[1].split() == ["1", "a", "colour-fallback", "42", lines[1].split()[-1]]
    c_before = _digests(work_set, [3])
    assert main(["objects", "remove", str(work_set), "b"]) == 0
    assert "removed object 2 'b'" in capsys.readouterr().out
    assert not (work_set / "obj_000002").exists() and not (work_set / "models" / "obj_000002.ply").exists()
    assert _digests(work_set, [3]) == c_before  # ids of the others stay, their files too
    assert sorted(json.loads((work_set / "models" / "models_info.json").read_text())) == ["1", "3"]
    fresh = tmp_path / "fresh"
    assert _onboard(meshes["a"], meshes["c"], "--out", fresh) == 0
    edited, new = _manifest(work_set), _manifest(fresh)
    assert (edited["e_app"], edited["g_dis"]) == (new["e_app"], new["g_dis"])  # exactly, not approximately
    strip = lambda objs: [{k: v for k, v in o.items() if k not in ("obj_id", "dir")} for o in objs]  # noqa: E731
    assert strip(edited["objects"]) == strip(new["objects"])
    assert {k: v for k, v in edited.items() if k not in ("objects", "onboarding", "clon_version")} == \
        {k: v for k, v in new.items() if k not in ("objects", "onboarding", "clon_version")}
    # re-adding gets a new id after the largest; the set statistics are those of the three objects again
    assert _onboard(meshes["b"], "--out", work_set, "--add") == 0
    assert [o["obj_id"] for o in _manifest(work_set)["objects"]] == [1, 3, 4]
    mem = osf.load_object_set(work_set)
    assert mem.g_dis == pytest.approx(osf.set_statistics(mem.objects)[1], abs=1e-12)
    capsys.readouterr()
    assert main(["objects", "remove", str(work_set), "9"]) == 2
    assert "no object '9' in the set" in capsys.readouterr().err
    assert main(["objects", "remove", str(work_set), "1"]) == 0 and main(["objects", "remove", str(work_set), "c"]) == 0
    capsys.readouterr()
    assert main(["objects", "remove", str(work_set), "b"]) == 2
    assert "is the set's only object" in capsys.readouterr().err
    assert [o["name"] for o in _manifest(work_set)["objects"]] == ["b"]


def test_names_are_printed_escaped(tmp_path, meshes, capsys):
    out = tmp_path / "set"
    assert _onboard(meshes["a"], meshes["b"], "--names", "a\x1b[2J,b", "--out", out) == 0
    capsys.readouterr()
    assert main(["objects", "list", str(out)]) == 0
    text = capsys.readouterr().out
    assert "\x1b" not in text and "a\\x1b[2J" in text
    assert main(["objects", "remove", str(out), "a\x1b[2J"]) == 0 and "\x1b" not in capsys.readouterr().out


def test_models_folder_of_mesh_files_is_in_mm_with_the_exact_diameter(tmp_path, capsys):
    rng = np.random.default_rng(3)
    mesh = trimesh.creation.icosphere(subdivisions=1)  # 42 vertices, perturbed so no symmetry makes it easy
    mesh.vertices = mesh.vertices * [4.0, 2.5, 1.5] + rng.normal(scale=0.3, size=mesh.vertices.shape)
    src = _ply(tmp_path / "pebble.ply", mesh, (90, 140, 200, 255))
    out = tmp_path / "set"
    assert _onboard(src, "--units", "cm", "--out", out) == 0
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert list(info) == ["1"]
    v_mm = np.asarray(mesh.vertices, np.float64) * 10.0
    brute = max(np.linalg.norm(v_mm[i] - v_mm, axis=1).max() for i in range(len(v_mm)))
    e = info["1"]
    assert e["diameter"] == pytest.approx(brute, abs=1e-5)
    assert [e["min_x"], e["min_y"], e["min_z"]] == pytest.approx(v_mm.min(axis=0))
    assert [e["size_x"], e["size_y"], e["size_z"]] == pytest.approx(np.ptp(v_mm, axis=0))
    assert not any(k.startswith("symmetries") for k in e)  # unknown for a plain mesh: none claimed
    written = trimesh.load(out / "models" / "obj_000001.ply", process=False)
    assert np.allclose(np.sort(written.vertices, axis=0), np.sort(v_mm, axis=0), atol=1e-4)
    assert (np.asarray(written.visual.vertex_colors)[:, :3] == [90, 140, 200]).all()


def test_bop_input_entries_pass_through_with_symmetries(tmp_path, meshes, capsys):
    bop = tmp_path / "bop_models"
    bop.mkdir()
    shutil.copyfile(meshes["c"], bop / "obj_000007.ply")
    rot_z180 = [-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    entry = {"diameter": 51.961524, "min_x": -15.0, "min_y": -15.0, "min_z": -15.0, "size_x": 30.0, "size_y": 30.0,
             "size_z": 30.0, "symmetries_discrete": [rot_z180],
             "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}], "name": "cube"}
    (bop / "models_info.json").write_text(json.dumps({"7": entry}))
    out = tmp_path / "set"
    assert _onboard(bop, "--out", out) == 0
    assert json.loads((out / "models" / "models_info.json").read_text()) == {"7": entry}
    assert (out / "models" / "obj_000007.ply").is_file()
    # added to another set, the entry keeps its symmetries under its new id
    assert _onboard(meshes["a"], "--out", tmp_path / "other") == 0
    assert _onboard(bop, "--out", tmp_path / "other", "--add") == 0
    info = json.loads((tmp_path / "other" / "models" / "models_info.json").read_text())
    assert sorted(info) == ["1", "2"] and info["2"] == entry


def test_synth_runs_on_a_set_onboarded_from_mesh_files(base_set, tmp_path, capsys):
    data = tmp_path / "data"
    rc = main(["synth", "--models", str(base_set / "models"), "--out", str(data), "--scenes", "1",
               "--images-per-scene", "1", "--seed", "0"])
    assert rc == 0, capsys.readouterr().err
    gt = json.loads((data / "test" / "000001" / "scene_gt.json").read_text())
    ids = {g["obj_id"] for g in gt["0"]}
    assert ids and ids <= {1, 2}
    ply = load_mesh_mm(data / "models" / "obj_000001.ply")
    assert np.ptp(np.asarray(ply.vertices), axis=0) == pytest.approx([40, 30, 20])
