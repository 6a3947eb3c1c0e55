"""`clon onboard --sample pybullet` end to end: a complete object set whose templates match the models.

The mask check is independent of OpenGL: every model triangle is projected with the stored pose and
intrinsics and rasterised (pixel-centre rule) by a small numba kernel; the rendered mask must agree
with that silhouette to within 2 px everywhere, for every view of every object.
"""

import json

import cv2
import numba
import numpy as np
import pytest

from clon.artifacts.object_set import N_TEMPLATES, load_object_set
from clon.cli import main
from clon.onboarding.meshes import load_mesh_mm
from clon.artifacts import cue_weights as cues


@numba.njit(cache=True)
def _raster(uv, faces, h, w):
    out = np.zeros((h, w), np.uint8)
    for f in range(faces.shape[0]):
        a, b, c = uv[faces[f, 0]], uv[faces[f, 1]], uv[faces[f, 2]]
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if area == 0:
            continue
        x0 = max(int(np.floor(min(a[0], b[0], c[0]))), 0)
        x1 = min(int(np.ceil(max(a[0], b[0], c[0]))), w - 1)
        y0 = max(int(np.floor(min(a[1], b[1], c[1]))), 0)
        y1 = min(int(np.ceil(max(a[1], b[1], c[1]))), h - 1)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                w0 = (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
                w1 = (c[0] - b[0]) * (y - b[1]) - (c[1] - b[1]) * (x - b[0])
                w2 = (a[0] - c[0]) * (y - c[1]) - (a[1] - c[1]) * (x - c[0])
                if (w0 >= 0 and w1 >= 0 and w2 >= 0) or (w0 <= 0 and w1 <= 0 and w2 <= 0):
                    out[y, x] = 1
    return out


def _max_outside(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance (px) from a pixel of ``a`` to the nearest pixel of ``b``."""
    if not a.any():
        return 0.0
    dist = cv2.distanceTransform((~b).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return float(dist[a].max())


@pytest.fixture(scope="module")
def sample_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("onboard") / "set"
    assert main(["onboard", "--sample", "pybullet", "--out", str(out)]) == 0
    return out


def test_sample_set_is_complete(sample_set):
    out = sample_set
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == "clon-object-set" and manifest["schema"] == 2
    assert [o["name"] for o in manifest["objects"]] == ["duck", "mug", "jenga", "lego", "teddy"]
    mem = load_object_set(out)
    assert len(mem.objects) == 5 and mem.generic_prompts == ("object", "small object")
    for o in mem.objects:
        t = o.templates
        assert t.rgb.shape == (N_TEMPLATES, 480, 640, 3) and t.rgb.dtype == np.uint8
        assert t.depth_mm.dtype == np.float32 and t.mask.dtype == bool
        assert np.array_equal(t.mask, t.depth_mm > 0)
        assert not t.rgb[~t.mask].any(), "background must be black"
        assert o.memory.source == "colour-fallback" and o.memory.phrases[0].endswith(" object")
        assert len(o.memory.view_ids) == 10
        assert o.model_points_mm.shape == (2048, 3)
        # stored per-object e_app is the mean HS entropy of its own stored views
        assert o.e_app == pytest.approx(float(np.mean(cues.view_entropies(t.rgb, t.mask))), abs=1e-9)
        assert (out / f"obj_{o.info.obj_id:06d}" / "views" / "templates.png").is_file()
    assert mem.e_app == pytest.approx(np.mean([o.e_app for o in mem.objects]))
    assert mem.g_dis == pytest.approx(cues.g_dis([o.info.bbox_size_mm for o in mem.objects]))
    # the duck and lego are yellow, the mug red (URDF colour / texture survive conversion)
    names = {o.info.name: o.memory.phrases[0] for o in mem.objects}
    assert names["duck"] == "Yellow object" and names["lego"] == "Yellow object" and names["mug"] == "Red object"


def test_every_template_mask_matches_projected_model(sample_set):
    out = sample_set
    mem = load_object_set(out)
    for o in mem.objects:
        mesh = load_mesh_mm(out / "models" / f"obj_{o.info.obj_id:06d}.ply")
        verts = np.asarray(mesh.vertices, np.float64)
        faces = np.asarray(mesh.faces, np.int64)
        t = o.templates
        for v in range(t.n_views):
            cam = verts @ t.R[v].T + t.t_mm[v]
            assert cam[:, 2].min() > 0
            uvw = cam @ t.K.T
            uv = uvw[:, :2] / uvw[:, 2:]
            sil = _raster(uv, faces, 480, 640).astype(bool)
            rendered = t.mask[v]
            err = max(_max_outside(rendered, sil), _max_outside(sil, rendered))
            assert err <= 2.0, f"{o.info.name} view {v}: mask differs from projection by {err:.2f} px"
            iou = (rendered & sil).sum() / (rendered | sil).sum()
            assert iou > 0.999, f"{o.info.name} view {v}: mask IoU with projection {iou:.5f}"
            # metric depth: the nearest rendered surface is the nearest model point (mm)
            assert t.depth_mm[v][rendered].min() == pytest.approx(cam[:, 2].min(), abs=0.01 * o.info.diameter_mm)
            assert t.depth_mm[v][rendered].max() <= cam[:, 2].max() + 0.5


def test_rerun_reuses_finished_objects(sample_set, capsys):
    out = sample_set
    before = (out / "obj_000002" / "object.json").stat().st_mtime_ns
    assert main(["onboard", "--sample", "pybullet", "--out", str(out)]) == 0
    assert "0 rendered, 5 reused" in capsys.readouterr().out
    assert (out / "obj_000002" / "object.json").stat().st_mtime_ns == before
    assert (out / "manifest.json").is_file()


def test_cli_reports_bad_input_without_traceback(tmp_path, capsys):
    rc = main(["onboard", str(tmp_path / "nope.stl"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "clon: error:" in err and "Traceback" not in err
    rc = main(["onboard", "--out", str(tmp_path / "o")])
    assert rc == 2 and "no object models given" in capsys.readouterr().err


def test_onboard_with_json_phrases_through_the_cli(tmp_path, capsys):
    """Regression: `--vlm json:FILE` crashed with AttributeError: 'JsonMemory' object has no attribute 'check'."""
    import trimesh

    mesh = trimesh.creation.box(extents=(40, 30, 20))
    mesh.visual.vertex_colors = np.tile((230, 200, 20, 255), (len(mesh.vertices), 1))
    (tmp_path / "brick.ply").write_bytes(mesh.export(file_type="ply"))
    phrases = tmp_path / "lm.json"  # paper LM-O format: "-1" = generic prompts, "<i>" = i-th object of the set
    phrases.write_text(json.dumps({"-1": ["object", "small object"], "0": ["Yellow toy brick", "Yellow object"]}))
    out = tmp_path / "set"
    rc = main(["onboard", str(tmp_path / "brick.ply"), "--vlm", f"json:{phrases}", "--out", str(out), "--no-previews"])
    assert rc == 0, capsys.readouterr().err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["objects"][0]["phrases"] == ["Yellow toy brick", "Yellow object"]
    assert manifest["objects"][0]["memory_source"] == f"json:{phrases}"
    assert manifest["generic_prompts"] == ["object", "small object"]
