"""The onboarded object set on disk: round trip, named errors, resumable and never falsely complete."""

import json
import shutil

import numpy as np
import pytest
import trimesh

from clon.artifacts import object_set as osf
from clon.onboarding import onboard as ob


def _box_file(path, extents, colour):
    m = trimesh.creation.box(extents=extents)
    m.visual.vertex_colors = np.tile(colour, (len(m.vertices), 1))
    path.write_bytes(m.export(file_type="ply"))
    return path


@pytest.fixture()
def meshes(tmp_path):
    return [_box_file(tmp_path / "red.ply", (40, 30, 20), (230, 20, 20, 255)),
            _box_file(tmp_path / "blue.ply", (30, 30, 30), (20, 20, 230, 255))]


def _config(out, **kw):
    return ob.OnboardConfig(out=out, progress=False, previews=False, **kw)


def test_round_trip_and_statistics(tmp_path, meshes):
    out = tmp_path / "set"
    report = ob.onboard(meshes, _config(out, metadata="industrial object"))
    assert report.rendered == [1, 2] and report.reused == []
    mem = osf.load_object_set(out)
    assert [o.info.name for o in mem.objects] == ["red", "blue"] and mem.metadata == "industrial object"
    assert [o.memory.phrases for o in mem.objects] == [["Red object"], ["Blue object"]]
    # uniform colours: the only hue/saturation spread comes from shading, so e_app is small
    assert 0 <= mem.e_app < 0.1
    iou = (30 * 30 * 20) / (40 * 30 * 20 + 30 ** 3 - 30 * 30 * 20)
    assert mem.g_dis == pytest.approx(1 - iou, abs=1e-6)
    o = mem.objects[0]
    assert o.templates.mask.dtype == bool and o.templates.R.shape == (42, 3, 3)
    saved = osf.load_object(out, 1)
    assert np.array_equal(saved.templates.rgb, o.templates.rgb)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["objects"][1]["phrases"] == ["Blue object"] and manifest["onboarding"]["vlm"] == "fallback"


def test_interrupted_run_leaves_no_complete_looking_set_and_resumes(tmp_path, meshes, monkeypatch):
    out = tmp_path / "set"
    real = ob.onboard_object
    calls = []

    def crash_on_second(model, index, *a, **kw):
        calls.append(model.info.obj_id)
        if index == 1:
            raise KeyboardInterrupt
        return real(model, index, *a, **kw)

    monkeypatch.setattr(ob, "onboard_object", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        ob.onboard(meshes, _config(out))
    assert not (out / "manifest.json").exists() and (out / "obj_000001" / "object.json").is_file()
    assert not (out / "obj_000002").exists()
    with pytest.raises(osf.ObjectSetError, match="manifest.json is missing"):
        osf.load_object_set(out)
    (out / ".obj_000002.tmp-999").mkdir()  # a leftover of a killed writer
    monkeypatch.setattr(ob, "onboard_object", real)
    report = ob.onboard(meshes, _config(out))
    assert report.reused == [1] and report.rendered == [2]
    assert not (out / ".obj_000002.tmp-999").exists()
    assert len(osf.load_object_set(out).objects) == 2


def test_changed_input_is_redone(tmp_path, meshes):
    out = tmp_path / "set"
    ob.onboard(meshes, _config(out))
    _box_file(meshes[1], (10, 30, 30), (20, 200, 20, 255))  # edit the second mesh
    report = ob.onboard(meshes, _config(out))
    assert report.reused == [1] and report.rendered == [2]
    assert osf.load_object_set(out).objects[1].memory.phrases == ["Green object"]
    # any setting that changes the result changes the fingerprint, so those objects are redone too
    from clon.onboarding.meshes import load_mesh_files

    (model,) = load_mesh_files(meshes[:1])
    base = ob.object_fingerprint(model, _config(out), 0)
    assert base == ob.object_fingerprint(model, _config(out), 0)
    for changed in (_config(out, metadata="household object"), _config(out, vlm="openai:http://h/v1#m"),
                    _config(out, distance_mm=400.0)):
        assert ob.object_fingerprint(model, changed, 0) != base


def test_named_errors_for_broken_sets(tmp_path, meshes):
    with pytest.raises(osf.ObjectSetError, match="not found"):
        osf.load_object_set(tmp_path / "nothing")
    out = tmp_path / "set"
    ob.onboard(meshes[:1], _config(out))
    m = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**m, "schema": 99}))
    with pytest.raises(osf.ObjectSetError, match="schema 99"):
        osf.load_object_set(out)
    (out / "manifest.json").write_text(json.dumps(m))
    (out / "obj_000001" / "depth" / "000003.png").write_bytes(b"truncated")
    with pytest.raises(osf.ObjectSetError, match=r"depth/000003.png: missing or not a readable PNG"):
        osf.load_object_set(out)
    (out / "obj_000001" / osf.TEMPLATES_JSON).write_text("{")
    with pytest.raises(osf.ObjectSetError, match="templates.json: unreadable or malformed"):
        osf.load_object_set(out)
    (out / "obj_000001" / osf.OBJECT_JSON).unlink()
    with pytest.raises(osf.ObjectSetError, match="missing or incomplete"):
        osf.load_object_set(out)


def _synthetic_object(depth_far_mm: float = 900.0, V: int = 3, H: int = 48, W: int = 64) -> osf.OnboardedObject:
    rng = np.random.default_rng(0)
    mask = np.zeros((V, H, W), bool)
    mask[:, 8:40, 10:50] = True
    depth = np.where(mask, rng.uniform(200.0, depth_far_mm, (V, H, W)), 0).astype(np.float32)
    depth[0, 8, 10] = 0.01  # a pixel with depth must stay a pixel with depth
    R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(V)])
    t = rng.normal(size=(V, 3)) * 100 + [0, 0, 500]
    templates = osf.Templates(rgb=rng.integers(0, 256, (V, H, W, 3), dtype=np.uint8), depth_mm=depth, mask=mask,
                              R=R, t_mm=t, K=np.array([[572.4114, 0, 32.1], [0, 573.57043, 24.2], [0, 0, 1]]))
    info = osf.ObjectInfo(3, "thing", 50.0, np.full(3, -25.0), np.full(3, 50.0))
    return osf.OnboardedObject(info=info, templates=templates, memory=osf.LinguisticMemory(["Thing"], "json:x"),
                               model_points_mm=rng.normal(size=(16, 3)).astype(np.float32), e_app=0.5)


@pytest.mark.parametrize("far_mm, scale", [(900.0, 0.1), (20_000.0, 0.5), (120_000.0, 2.0)])
def test_templates_round_trip_lossless_rgb_mask_depth_within_scale(tmp_path, far_mm, scale):
    obj = _synthetic_object(far_mm)
    d = osf.save_object(tmp_path, obj, previews=False)
    assert json.loads((d / osf.TEMPLATES_JSON).read_text())["depth_scale"] == scale
    assert not (d / osf.LEGACY_TEMPLATES_FILE).exists() and len(list((d / "depth").glob("*.png"))) == 3
    t, t0 = osf.load_object(tmp_path, 3).templates, obj.templates
    assert np.array_equal(t.rgb, t0.rgb) and np.array_equal(t.mask, t0.mask) and t.mask.dtype == bool
    assert np.array_equal(t.R, t0.R) and np.array_equal(t.t_mm, t0.t_mm) and np.array_equal(t.K, t0.K)
    assert t.depth_mm.dtype == np.float32 and np.array_equal(t.depth_mm > 0, t0.depth_mm > 0)
    err = np.abs(t.depth_mm.astype(np.float64) - t0.depth_mm)[t0.depth_mm > 0.1]
    assert err.max() <= scale / 2 + 1e-3 * scale and err.max() <= 1.0


def test_depth_beyond_16_bit_range_is_a_named_error(tmp_path):
    with pytest.raises(osf.ObjectSetError, match="beyond 16-bit depth"):
        osf.save_object(tmp_path, _synthetic_object(200_000.0), previews=False)


def test_schema_1_sets_still_load_and_are_re_rendered(tmp_path, meshes):
    """A set written before the PNG layout (one uncompressed templates.safetensors) still loads exactly."""
    from safetensors.numpy import save_file

    out = tmp_path / "set"
    ob.onboard(meshes[:1], _config(out))
    new = osf.load_object(out, 1).templates
    d = out / "obj_000001"
    for sub in ("rgb", "depth", "mask"):
        shutil.rmtree(d / sub)
    (d / osf.TEMPLATES_JSON).unlink()
    legacy_depth = new.depth_mm + np.float32(0.03) * new.mask  # schema 1 stored float32 depth exactly
    save_file({"rgb": new.rgb, "depth_mm": legacy_depth, "mask": new.mask.astype(np.uint8), "R": new.R,
               "t_mm": new.t_mm, "K": new.K}, str(d / osf.LEGACY_TEMPLATES_FILE))
    for f in (d / osf.OBJECT_JSON, out / osf.MANIFEST):
        f.write_text(json.dumps({**json.loads(f.read_text()), "schema": 1}))
    old = osf.load_object_set(out).objects[0].templates
    assert np.array_equal(old.rgb, new.rgb) and np.array_equal(old.mask, new.mask)
    assert np.array_equal(old.depth_mm, legacy_depth)
    report = ob.onboard(meshes[:1], _config(out))  # a re-run upgrades it
    assert report.rendered == [1] and not (d / osf.LEGACY_TEMPLATES_FILE).exists()
    assert json.loads((out / osf.MANIFEST).read_text())["schema"] == osf.OBJECT_SET_SCHEMA == 2


def _synthetic_set(tmp_path):
    obj = _synthetic_object()
    osf.save_object(tmp_path, obj, previews=False)
    osf.write_manifest(tmp_path, osf.ObjectSetMemory(objects=[obj], e_app=0.5, g_dis=0.4))
    return tmp_path, tmp_path / osf.object_dir_name(3)


@pytest.mark.parametrize("member", [osf.MANIFEST, f"obj_000003/{osf.OBJECT_JSON}", f"obj_000003/{osf.TEMPLATES_JSON}",
                                    f"obj_000003/{osf.MEMORY_FILE}"])
@pytest.mark.parametrize("how,match", [("duplicate", "duplicate key 'zz'"), ("deep", "recursion"),
                                       ("bytes", "unreadable or malformed JSON")])
def test_crafted_json_files_of_a_set_are_named_errors(tmp_path, member, how, match):
    """Every JSON file of the set is read strictly: a key given twice kept the last value, 100k-deep nesting
    raised RecursionError, invalid UTF-8 a UnicodeDecodeError."""
    set_dir, _ = _synthetic_set(tmp_path)
    path = set_dir / member
    assert osf.load_object_set(set_dir).objects[0].info.name == "thing"
    text = path.read_text()
    crafted = {"duplicate": text.replace("{", '{"zz": 1, "zz": 2, ', 1).encode(), "deep": b"[" * 100_000,
               "bytes": b'{"a": "\xff"}'}[how]
    path.write_bytes(crafted)
    with pytest.raises(osf.ObjectSetError, match=match) as err:
        osf.load_object_set(set_dir)
    assert path.name in str(err.value)


@pytest.mark.parametrize("edit", [lambda m: m.pop("e_app"), lambda m: m.update(objects=[{"id": 3}]),
                                  lambda m: m.update(g_dis=10**400), lambda m: m.update(objects=7)])
def test_malformed_set_manifest_fields_are_named(tmp_path, edit):
    set_dir, _ = _synthetic_set(tmp_path)
    m = json.loads((set_dir / osf.MANIFEST).read_text())
    edit(m)
    (set_dir / osf.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(osf.ObjectSetError, match=r"manifest.json: malformed"):
        osf.load_object_set(set_dir)


def test_unfinished_object_message_escapes_its_name(tmp_path):
    obj = _synthetic_object()
    obj.info.name = "thing\x1b[2J"
    with pytest.raises(osf.ObjectSetError) as err:
        osf.write_manifest(tmp_path, osf.ObjectSetMemory(objects=[obj], e_app=0.5, g_dis=0.4))
    assert "\x1b" not in str(err.value) and "thing\\x1b[2J" in str(err.value)


@pytest.mark.parametrize("edit", [lambda t: t.update(image_size=[100_000, 100_000]), lambda t: t.update(image_size=[64, True]),
                                  lambda t: t.update(depth_scale=10**400), lambda t: t.update(n_views=0, views=[])])
def test_templates_json_sizes_are_bounded_before_any_buffer(tmp_path, edit):
    """``image_size`` sized the template buffers before any PNG was read: 100000 x 100000 asked for 30 GB a view."""
    _, obj_dir = _synthetic_set(tmp_path)
    meta = json.loads((obj_dir / osf.TEMPLATES_JSON).read_text())
    edit(meta)
    (obj_dir / osf.TEMPLATES_JSON).write_text(json.dumps(meta))
    with pytest.raises(osf.ObjectSetError, match="templates.json: unreadable or malformed"):
        osf.read_templates(obj_dir)


def test_find_object_by_name_or_id_and_set_statistics(tmp_path):
    """What `clon objects remove` and `clon onboard --replace` resolve, and the one set-statistics function."""
    records = [{"obj_id": 1, "name": "mug"}, {"obj_id": 4, "name": "duck"}, {"obj_id": 5, "name": "duck"}]
    assert osf.find_object(tmp_path, records, "mug")["obj_id"] == 1
    assert osf.find_object(tmp_path, records, "4")["obj_id"] == 4
    with pytest.raises(osf.ObjectSetError, match=r"2 objects are named 'duck' \(4 'duck', 5 'duck'\); give the id"):
        osf.find_object(tmp_path, records, "duck")
    with pytest.raises(osf.ObjectSetError, match="no object 'cup' in the set; it holds 1 'mug', 4 'duck', 5 'duck'"):
        osf.find_object(tmp_path, records, "cup")

    def obj(size, e):
        info = osf.ObjectInfo(1, "x", 1.0, np.zeros(3), np.asarray(size, float))
        return osf.OnboardedObject(info=info, templates=None, memory=None, model_points_mm=None, e_app=e)

    assert osf.set_statistics([obj((1, 1, 1), 0.2)]) == (0.2, 1.0)  # one object: g_dis defined as 1
    e, g = osf.set_statistics([obj((2, 1, 1), 0.2), obj((1, 1, 1), 0.4)])
    assert e == pytest.approx(0.3) and g == pytest.approx(0.5)  # centre-aligned boxes: IoU 1/2


def test_remove_object_outside_the_cli(tmp_path, meshes):
    out = tmp_path / "set"
    ob.onboard(meshes, _config(out))
    gone, mem = osf.remove_object(out, "red")
    assert gone["obj_id"] == 1 and [o.info.obj_id for o in mem.objects] == [2]
    assert osf.read_manifest(out)["g_dis"] == 1.0 and not (out / "obj_000001").exists()
    assert list(osf.read_models_info(out)) == ["2"] and not (out / "models" / "obj_000001.ply").exists()
    assert osf.load_object_set(out).objects[0].info.name == "blue"
    with pytest.raises(osf.ObjectSetError, match="only object"):
        osf.remove_object(out, 2)
