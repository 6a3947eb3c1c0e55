"""`clon bundle add | remove | replace`: an edited bundle equals a fresh pack of the same set (arrays within
fp32 round-off, the same manifest up to its creation time, the same detections), its graphs are the
earlier bundle's members byte for byte, and it runs with torch and transformers blocked."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from clon.artifacts.bundle import read_bundle
from clon.artifacts.manifest import GENERIC_PROMPTS
from clon.artifacts.object_set import (
    LinguisticMemory, ObjectInfo, ObjectSetMemory, OnboardedObject, Templates, save_object, write_manifest,
)
from clon.artifacts import cue_weights as cues
from clon.cli import main
from clon.errors import ClonError

VIEWS, H, W = 6, 96, 128
IDENTITY = {"model": {"weights": "random-tiny", "seed": 0}, "exporter": {"clon": "test"}, "precision": "fp32"}


def synthetic_object(obj_id: int, name: str, colour, size_mm, phrases) -> OnboardedObject:
    """A box-shaped object seen from VIEWS poses: enough for descriptors, phrases and cue statistics."""
    rng = np.random.default_rng(obj_id)
    rgb = np.zeros((VIEWS, H, W, 3), np.uint8)
    mask = np.zeros((VIEWS, H, W), bool)
    for v in range(VIEWS):
        y0, x0 = 20 + 3 * v, 30 + 4 * v
        mask[v, y0:y0 + 40, x0:x0 + 50] = True
        noise = rng.integers(0, 40, size=(H, W, 3))
        rgb[v][mask[v]] = np.clip(np.asarray(colour) + noise[mask[v]], 0, 255).astype(np.uint8)
    depth = np.where(mask, 400.0, 0.0).astype(np.float32)
    R = np.tile(np.eye(3), (VIEWS, 1, 1))
    t = np.tile([0.0, 0.0, 400.0], (VIEWS, 1))
    K = np.array([[500.0, 0, W / 2], [0, 500.0, H / 2], [0, 0, 1]])
    size = np.asarray(size_mm, np.float64)
    info = ObjectInfo(obj_id, name, float(np.linalg.norm(size)), -size / 2, size)
    points = (rng.random((500, 3)) - 0.5) * size
    memory = LinguisticMemory(list(phrases), "json:test")
    e = float(np.mean(cues.view_entropies(rgb, mask)))
    return OnboardedObject(info, Templates(rgb, depth, mask, R, t, K), memory, points.astype(np.float32), e)


OBJECTS = {
    "duck": (1, (200, 180, 20), (40, 30, 35), ["yellow duck", "rubber duck"]),
    "mug": (2, (180, 30, 30), (80, 80, 95), ["red mug"]),
    "can": (3, (30, 160, 40), (66, 66, 120), ["green can", "soda can", "tin"]),
    "can2": (3, (30, 40, 170), (60, 60, 110), ["blue can"]),  # replaces can: same id, another object
}


def write_set(folder: Path, names) -> Path:
    objs = [synthetic_object(OBJECTS[n][0], "can" if n == "can2" else n, *OBJECTS[n][1:]) for n in names]
    for o in objs:
        save_object(folder, o, previews=False)
    memory = ObjectSetMemory(objects=objs, e_app=float(np.mean([o.e_app for o in objs])),
                             g_dis=cues.g_dis(np.stack([o.info.bbox_size_mm for o in objs])),
                             generic_prompts=GENERIC_PROMPTS, clon_version="test")
    write_manifest(folder, memory)
    return folder


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("sets")
    return {key: write_set(root / key, names) for key, names in
            {"ab": ("duck", "mug"), "abc": ("duck", "mug", "can"), "abc2": ("duck", "mug", "can2"),
             "c": ("can",)}.items()}


@pytest.fixture(scope="module")
def pack(tiny_models, tiny_export):
    """A fresh pack of an object set with the tiny graphs: the reference an edit must equal."""
    from clon.export.dinov3_onnx import dinov3_preprocessing
    from clon.export.pack import pack_bundle
    from clon.export.sam3_onnx import sam3_preprocessing

    sam3, dinov3 = tiny_models
    prep = {"sam3": sam3_preprocessing(sam3.model), "dinov3": dinov3_preprocessing(dinov3)}

    def run(object_set, out):
        return pack_bundle(object_set, tiny_export.graphs, out, {"sam3": sam3.info, "descriptor": dinov3.info},
                           tokenizer=tiny_export.tokenizer, preprocessing=prep, parity={"dinov3": {"cls_token": 1e-6}},
                           identities={g: IDENTITY for g in tiny_export.graphs})
    return run


@pytest.fixture(scope="module")
def bundles(pack, sets, tmp_path_factory):
    root = tmp_path_factory.mktemp("bundles")
    return {key: pack(sets[key], root / f"{key}.clon") for key in ("ab", "abc", "abc2")}


def comparable_manifest(path) -> dict:
    m = read_bundle(path).raw_manifest
    m.pop("created")
    m["members"].pop("arrays.safetensors")  # its bytes differ by fp32 round-off at most: compared as arrays
    return m


def assert_same_bundle(edited, fresh) -> None:
    a, b = read_bundle(edited), read_bundle(fresh)
    assert sorted(a.arrays) == sorted(b.arrays)
    for k in a.arrays:
        assert a.arrays[k].dtype == b.arrays[k].dtype, k
        np.testing.assert_allclose(a.arrays[k].astype(np.float64), b.arrays[k].astype(np.float64),
                                   rtol=1e-5, atol=1e-6, err_msg=k)
    assert comparable_manifest(edited) == comparable_manifest(fresh)


def graph_member_bytes(path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {n: zf.read(n) for n in zf.namelist() if n.startswith(("models/", "tokenizer/"))}


def test_add_equals_a_fresh_pack_of_the_whole_set(bundles, sets, tmp_path, capsys):
    out = tmp_path / "added.clon"
    assert main(["bundle", "add", str(bundles["ab"]), "--objects", str(sets["abc"]), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "added: can; removed: none" in printed
    old, new = read_bundle(bundles["ab"]).manifest.cues, read_bundle(bundles["abc"]).manifest.cues
    assert f"w_sem {old.w_sem:.3f} -> {new.w_sem:.3f}" in printed and f"s_dis {old.s_dis:.3f} -> {new.s_dis:.3f}" in printed
    assert (old.s_dis, old.g_dis) != (new.s_dis, new.g_dis)  # the set statistics did move: the line means something
    assert_same_bundle(out, bundles["abc"])
    assert graph_member_bytes(out) == graph_member_bytes(bundles["ab"])
    assert {g.identity["model"]["weights"] for g in read_bundle(out).manifest.graphs.values()} == {"random-tiny"}


def cached_files(cache: Path) -> set[str]:
    return {p.name for p in cache.rglob("*") if p.is_file()} if cache.exists() else set()


def test_an_edit_extracts_only_the_graphs_it_runs(bundles, sets, tmp_path, monkeypatch):
    """The vision, decoder and mask graphs are only carried over: copied member to member (checked against the
    bundle's sha256 as they are copied), never extracted to the cache; a removal runs no graph at all."""
    monkeypatch.setenv("CLON_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "removed.clon"
    assert main(["bundle", "remove", str(bundles["abc"]), "can", "--out", str(out)]) == 0
    assert cached_files(tmp_path / "cache") == set()
    assert graph_member_bytes(out) == graph_member_bytes(bundles["abc"])
    out = tmp_path / "added.clon"
    assert main(["bundle", "add", str(bundles["ab"]), "--objects", str(sets["abc"]), "--out", str(out)]) == 0
    graphs = read_bundle(bundles["ab"]).manifest.graphs
    run = {Path(m).name for g in ("dinov3", "sam3_text") for m in (graphs[g].member, *graphs[g].external_data)}
    assert len(graphs) >= 4 and cached_files(tmp_path / "cache") == run | {"tokenizer.json"}
    assert graph_member_bytes(out) == graph_member_bytes(bundles["ab"])


def test_remove_equals_a_fresh_pack_without_the_object(bundles, tmp_path):
    out = tmp_path / "removed.clon"
    assert main(["bundle", "remove", str(bundles["abc"]), "can", "--out", str(out)]) == 0
    assert_same_bundle(out, bundles["ab"])


def test_replace_equals_a_fresh_pack_with_the_new_object(bundles, sets, tmp_path):
    out = tmp_path / "replaced.clon"
    assert main(["bundle", "replace", str(bundles["abc"]), "can", "--objects", str(sets["abc2"]), "--out", str(out)]) == 0
    assert_same_bundle(out, bundles["abc2"])
    before = read_bundle(bundles["abc"]).arrays["prompt_features"]
    assert read_bundle(out).arrays["prompt_features"].shape[0] == before.shape[0] - 2  # 3 phrases became 1


def test_edited_bundle_detects_as_the_fresh_one(bundles, sets, tmp_path):
    from clon.runtime.config import DetectorConfig
    from clon.runtime.detector import Detector

    out = tmp_path / "added.clon"
    assert main(["bundle", "add", str(bundles["ab"]), "--objects", str(sets["abc"]), "--out", str(out)]) == 0
    rng = np.random.default_rng(7)
    image = rng.integers(0, 255, size=(120, 160, 3), dtype=np.uint8)
    image[30:80, 40:110] = (30, 160, 40)
    config = DetectorConfig(kept_per_prompt=5)
    got = [Detector.from_bundle(p, config).detect(image) for p in (out, bundles["abc"])]
    assert len(got[0]) > 0  # the check compares detections, not two empty lists
    for key in ("boxes_xyxy", "scores", "object_ids", "s_sem", "s_app", "proposal_scores"):
        np.testing.assert_allclose(getattr(got[0], key), getattr(got[1], key), rtol=1e-4, atol=1e-5, err_msg=key)
    assert got[0].object_names == got[1].object_names


def test_edit_refusals_name_the_object(bundles, sets, tmp_path):
    from clon.export.bundle_edit import edit_bundle

    out = tmp_path / "x.clon"
    with pytest.raises(ClonError, match=r"no object 'teapot' \(objects: duck, mug, can\)"):
        edit_bundle(bundles["abc"], out, remove=["teapot"])
    with pytest.raises(ClonError, match=r"already has object 'can' \(obj_id 3\).*clon bundle replace"):
        edit_bundle(bundles["abc"], out, add_from=sets["abc2"], add_names=["can"])
    with pytest.raises(ClonError, match="nothing to add"):
        edit_bundle(bundles["abc"], out, add_from=sets["ab"])
    with pytest.raises(ClonError, match="would leave no object"):
        edit_bundle(bundles["ab"], out, remove=["duck", "mug"])
    assert not out.exists()


BLOCKED = """
import sys
sys.modules['torch'] = None
sys.modules['transformers'] = None
import resource, time
from clon.cli import main
t = time.perf_counter()
rc = main(sys.argv[1:])
assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None and m.split('.')[0] == 'torch']
print(f"EDIT rc={rc} seconds={time.perf_counter() - t:.2f} maxrss_mb={resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
"""


def test_add_runs_with_torch_blocked(bundles, sets, tmp_path):
    out = tmp_path / "blocked.clon"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.run([sys.executable, "-c", BLOCKED, "bundle", "add", str(bundles["ab"]), "--objects",
                           str(sets["abc"]), "--name", "can", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "EDIT rc=0" in proc.stdout, proc.stdout
    print(proc.stdout.splitlines()[-1])
    assert_same_bundle(out, bundles["abc"])


def test_cli_refusal_is_one_line_exit_2(bundles, tmp_path, capsys):
    out = tmp_path / "x.clon"
    assert main(["bundle", "remove", str(bundles["ab"]), "teapot", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("clon: error: ") and "no object 'teapot' (objects: duck, mug)" in err[0]
    assert not out.exists()
