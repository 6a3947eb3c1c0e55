"""Bundle container: round trip, and every damaged or crafted file refused with a named BundleError —
without writing outside the cache, allocating what the manifest claims or trusting a swapped cache."""

from __future__ import annotations

import json
import os
import random
import re
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clon.artifacts.bundle import ARRAYS, MANIFEST, BundleError, read_bundle, summary, write_bundle
from clon.display import printable
from clon.artifacts.manifest import (
    BUNDLE_SCHEMA, CueRecord, Manifest, ObjectEntry, PromptEntry, check_member_name, graph_spec, parse_manifest,
)

C, V, N, D = 2, 3, 4, 8  # objects, views, patches (2 x 2 grid of a 32-px crop), channels


def contract_arrays(n_obj=C, n_prompts=2):
    rng = np.random.default_rng(0)
    return {
        "template_cls": rng.normal(size=(n_obj, V, D)).astype(np.float32),
        "template_patches": rng.normal(size=(n_obj, V, N, D)).astype(np.float16),
        "template_patch_valid": np.ones((n_obj, V, N), np.uint8),
        "template_R": np.tile(np.eye(3), (n_obj, V, 1, 1)),
        "template_t_mm": np.zeros((n_obj, V, 3)),
        "model_points_mm": rng.normal(size=(n_obj, 5, 3)).astype(np.float32),
        "bbox_size_mm": np.ones((n_obj, 3)),
        "diameter_mm": np.ones(n_obj),
        "prompt_features": rng.normal(size=(n_prompts, 32, 4)).astype(np.float32),
        "prompt_mask": np.ones((n_prompts, 32), np.int64),
    }


def contract_manifest(graphs) -> Manifest:
    from clon.artifacts.manifest import DescriptorPreprocessing, DescriptorSpec

    return Manifest(
        clon_version="test", created="now", models={"dinov3": {"source": "test", "random_weights": True}},
        precision="fp32", graphs=graphs,
        objects=(ObjectEntry(1, "duck", 0), ObjectEntry(2, "mug", 1)),
        prompts=(PromptEntry("object"), PromptEntry("yellow duck", 1, 0)),
        cues=CueRecord(0.5, 0.1, 0.5, 0.5, 0.3, 0.2, 3.0, 0.25),
        descriptor=DescriptorPreprocessing(size=32, patch=16), descriptor_model=DescriptorSpec(dim=D),
    )


@pytest.fixture()
def bundle_file(tmp_path):
    graph = tmp_path / "g.onnx"
    graph.write_bytes(b"\x08\x07" + bytes(range(256)) * 40)
    data = tmp_path / "g.onnx.data"
    data.write_bytes(np.arange(5000, dtype=np.float32).tobytes())
    arrays = contract_arrays()
    spec = graph_spec("dinov3", "models/g.onnx", ["models/g.onnx.data"])
    out = tmp_path / "b.clon"
    write_bundle(out, contract_manifest({"dinov3": spec}), {"models/g.onnx": graph, "models/g.onnx.data": data}, arrays)
    return out, arrays, graph, data


def rewrite(src, dst, edit_manifest=None, extra=(), drop=(), compress=None):
    """Copy bundle ``src`` to ``dst`` with an edited manifest and/or added/removed raw members."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if info.filename in drop:
                continue
            data = zin.read(info.filename)
            if info.filename == MANIFEST and edit_manifest is not None:
                m = json.loads(data)
                edit_manifest(m)
                data = json.dumps(m).encode()
            zout.writestr(info.filename, data, compress_type=compress or zipfile.ZIP_STORED)
        for name, data in extra:
            zout.writestr(name, data)
    return dst


def test_round_trip(bundle_file, tmp_path):
    path, arrays, graph, data = bundle_file
    b = read_bundle(path, cache_dir=tmp_path / "cache")
    assert b.random_weights and b.manifest.schema == BUNDLE_SCHEMA
    for k, v in arrays.items():
        np.testing.assert_array_equal(b.arrays[k], v)
        assert b.arrays[k].dtype == v.dtype
    gp = b.graph_path("dinov3")
    assert gp.read_bytes() == graph.read_bytes()
    assert (gp.parent / "g.onnx.data").read_bytes() == data.read_bytes()  # external data beside its graph
    assert gp.parent.name == b.members["models/g.onnx"].sha256  # cache folder named by content, not by name
    b2 = read_bundle(path, cache_dir=tmp_path / "cache")
    assert b2.graph_path("dinov3") == gp
    with zipfile.ZipFile(path) as zf:
        assert all(i.compress_type == zipfile.ZIP_STORED for i in zf.infolist())
        m = json.loads(zf.read(MANIFEST))
    assert set(m["members"]) == {ARRAYS, "models/g.onnx", "models/g.onnx.data"}
    assert m["graphs"]["dinov3"]["outputs"] == ["cls_token", "patch_tokens"]
    text = summary(b)
    assert "RANDOM weights" in text and "duck" in text


def test_written_bundle_honours_the_umask(tmp_path):
    """A bundle copied to the robot must be readable by a service user (mkstemp alone gives 0600)."""
    g = tmp_path / "g.onnx"
    g.write_bytes(b"graph")
    old = os.umask(0o022)
    try:
        out = write_bundle(tmp_path / "u.clon", contract_manifest({"dinov3": graph_spec("dinov3", "models/g.onnx")}),
                           {"models/g.onnx": g}, contract_arrays())
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644


def test_not_a_zip(tmp_path):
    p = tmp_path / "x.clon"
    p.write_bytes(b"hello, not a zip at all")
    with pytest.raises(BundleError, match="not a zip"):
        read_bundle(p)


def test_missing_file(tmp_path):
    with pytest.raises(BundleError, match="does not exist"):
        read_bundle(tmp_path / "nope.clon")


def test_truncated(bundle_file, tmp_path):
    path = bundle_file[0]
    raw = path.read_bytes()
    cut = tmp_path / "cut.clon"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(BundleError):
        read_bundle(cut)


def test_tampered_member_fails_checksum(bundle_file, tmp_path):
    path = bundle_file[0]
    raw = bytearray(path.read_bytes())
    i = raw.find(bytes(range(256)))
    assert i > 0
    raw[i + 10] ^= 0xFF  # flip one byte inside the stored graph member
    bad = tmp_path / "bad.clon"
    bad.write_bytes(bytes(raw))
    b = read_bundle(bad, cache_dir=tmp_path / "c2")
    with pytest.raises(BundleError, match="sha256|cannot be read"):
        b.graph_path("dinov3")


def test_member_copy_is_written_byte_for_byte_and_checked_while_it_is_copied(bundle_file, tmp_path):
    """A member carried over from another bundle is copied from that bundle's file, not from a cache, and a member
    whose bytes no longer match that bundle's sha256 fails the write, which then leaves no file."""
    from clon.artifacts.bundle import MemberCopy

    path, arrays, graph, data = bundle_file
    b = read_bundle(path, cache_dir=tmp_path / "cache")
    out = tmp_path / "copied.clon"
    files = {"models/g.onnx": b.member_copy("models/g.onnx"), "models/g.onnx.data": data}
    write_bundle(out, b.manifest, files, arrays)
    assert not (tmp_path / "cache").exists()  # nothing extracted to copy it
    copied = read_bundle(out, cache_dir=tmp_path / "cache2")
    assert copied.members["models/g.onnx"] == b.members["models/g.onnx"]
    assert copied.graph_path("dinov3").read_bytes() == graph.read_bytes()
    raw = bytearray(path.read_bytes())
    raw[raw.find(bytes(range(256))) + 10] ^= 0xFF  # one byte of the stored graph, the manifest unchanged
    bad = tmp_path / "bad.clon"
    bad.write_bytes(bytes(raw))
    out2 = tmp_path / "from-bad.clon"
    src = read_bundle(bad, cache_dir=tmp_path / "cache3").member_copy("models/g.onnx")
    with pytest.raises(BundleError, match=r"bad\.clon: member 'models/g\.onnx' (fails its sha256|cannot be read)"):
        write_bundle(out2, b.manifest, {"models/g.onnx": src, "models/g.onnx.data": data}, arrays)
    assert not out2.exists()
    stale = MemberCopy(path, "models/g.onnx", "0" * 64, b.members["models/g.onnx"].size)  # good bytes, another sha256
    with pytest.raises(BundleError, match="fails its sha256 check"):
        write_bundle(out2, b.manifest, {"models/g.onnx": stale, "models/g.onnx.data": data}, arrays)
    assert not out2.exists()


@pytest.mark.parametrize("schema,word", [(99, "newer"), (1, "older")])
def test_other_schema_refused(bundle_file, tmp_path, schema, word):
    bad = rewrite(bundle_file[0], tmp_path / "s.clon", lambda m: m.update(schema=schema))
    with pytest.raises(BundleError, match=word):
        read_bundle(bad)


def test_extra_member_refused(bundle_file, tmp_path):
    path = bundle_file[0]
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("models/evil.onnx", b"x")
    with pytest.raises(BundleError, match="not in the manifest"):
        read_bundle(path)


def test_write_is_atomic_on_missing_member(tmp_path):
    out = tmp_path / "b.clon"
    with pytest.raises(BundleError, match="does not exist"):
        write_bundle(out, contract_manifest({}), {"models/g.onnx": tmp_path / "missing.onnx"}, {})
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------ crafted names


@pytest.mark.parametrize("name", ["/abs/evil.onnx", "../../evil.onnx", "models/../../evil.onnx", "models/..",
                                  "models\\evil.onnx", "C:/evil.onnx", "models/sub/evil.onnx", "other/x.onnx",
                                  "models/.bashrc", "", "models/"])
def test_member_names_outside_the_contract_are_refused(name):
    with pytest.raises(BundleError, match="invalid bundle member name"):
        check_member_name(name)


@pytest.mark.parametrize("evil", ["/tmp/ESCAPE/evil.onnx", "../../ESCAPE/evil.onnx"])
def test_traversal_member_never_writes_outside_the_cache(bundle_file, tmp_path, evil):
    """The exploit: a graph member named with an absolute or '..' path was extracted where it pointed."""
    outside = tmp_path / "outside"
    outside.mkdir()
    target = outside / "evil.onnx"
    target.write_bytes(b"untouched")
    name = evil.replace("/tmp/ESCAPE", str(outside)).replace("../../ESCAPE", os.path.relpath(outside, tmp_path / "cache" / "x"))

    def edit(m):
        m["members"][name] = m["members"].pop("models/g.onnx")
        m["graphs"]["dinov3"]["member"] = name

    with zipfile.ZipFile(bundle_file[0]) as zin:
        graph_bytes = zin.read("models/g.onnx")
    bad = rewrite(bundle_file[0], tmp_path / "t.clon", edit, extra=[(name, graph_bytes)], drop=("models/g.onnx",))
    with pytest.raises(BundleError, match="invalid bundle member name"):
        b = read_bundle(bad, cache_dir=tmp_path / "cache")
        b.verify_all()
    assert target.read_bytes() == b"untouched"


def test_duplicate_members_refused(bundle_file, tmp_path):
    import warnings

    bad = tmp_path / "dup.clon"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about the duplicate we are writing on purpose
        rewrite(bundle_file[0], bad, extra=[("models/g.onnx", b"other graph")])
    with pytest.raises(BundleError, match="duplicate"):
        read_bundle(bad)


def test_compressed_member_refused(bundle_file, tmp_path):
    """A deflated member could expand far beyond the file (zip bomb): every member must be stored."""
    bad = rewrite(bundle_file[0], tmp_path / "z.clon", compress=zipfile.ZIP_DEFLATED)
    with pytest.raises(BundleError, match="compressed"):
        read_bundle(bad)


def test_oversized_manifest_refused(bundle_file, tmp_path, monkeypatch):
    import clon.artifacts.bundle as bundle_mod

    monkeypatch.setattr(bundle_mod, "MAX_MANIFEST_BYTES", 100)
    with pytest.raises(BundleError, match="exceeds the limit"):
        read_bundle(bundle_file[0])


# --------------------------------------------------------------------------------- crafted manifests


@pytest.mark.parametrize("edit,field", [
    (lambda m: m["preprocessing"]["dinov3"].update(size=100000), "preprocessing.dinov3.size"),
    (lambda m: m["preprocessing"]["dinov3"].update(patch=0), "preprocessing.dinov3.patch"),
    (lambda m: m["preprocessing"]["dinov3"].update(size=40), "preprocessing.dinov3.size"),
    (lambda m: m["preprocessing"]["dinov3"].update(std=[0, 1, 1]), "preprocessing.dinov3.std[0]"),
    (lambda m: m["objects"][0].update(obj_id="one"), "objects[0].obj_id"),
    (lambda m: m["objects"][1].update(obj_id=1), "objects[].obj_id"),
    (lambda m: m["objects"].clear(), "objects"),
    (lambda m: m["prompts"][1].update(obj_id=77), "prompts[1].obj_id"),
    (lambda m: m["prompts"][0].update(text=None), "prompts[0].text"),
    (lambda m: m["cues"].update(w_sem=float("nan")), "cues.w_sem"),
    (lambda m: m["cues"].update(w_sem=0, w_app=0, w_geo=0), "cues.w_sem/w_app/w_geo"),
    (lambda m: m["cues"].pop("w_geo"), "cues.w_geo"),
    (lambda m: m.update(precision="fp64"), "precision"),
    (lambda m: m["graphs"].update(evil=m["graphs"]["dinov3"]), "graphs"),
    (lambda m: m["members"][ARRAYS].update(sha256="xyz"), f"members.{ARRAYS}.sha256"),
])
def test_crafted_manifest_field_is_named(bundle_file, tmp_path, edit, field):
    bad = rewrite(bundle_file[0], tmp_path / "m.clon", edit)
    with pytest.raises(BundleError) as err:
        read_bundle(bad)
    assert f"'{field}'" in str(err.value)


def test_graph_signature_in_manifest_must_be_the_contract(bundle_file, tmp_path):
    bad = rewrite(bundle_file[0], tmp_path / "g.clon", lambda m: m["graphs"]["dinov3"].update(outputs=["x"]))
    with pytest.raises(BundleError, match="signature"):
        read_bundle(bad)


def test_array_shapes_checked_against_the_manifest_before_loading(bundle_file, tmp_path):
    """Three objects in the manifest, arrays for two: refused from the safetensors header."""
    def edit(m):
        m["objects"].append({"obj_id": 3, "name": "box", "index": 2})

    bad = rewrite(bundle_file[0], tmp_path / "a.clon", edit)
    b = read_bundle(bad)
    with pytest.raises(BundleError, match="template_cls.*shape"):
        _ = b.arrays


def test_nan_arrays_refused(tmp_path):
    arrays = contract_arrays()
    arrays["template_cls"][0, 0, 0] = np.nan
    g = tmp_path / "g.onnx"
    g.write_bytes(b"graph")
    out = write_bundle(tmp_path / "n.clon", contract_manifest({"dinov3": graph_spec("dinov3", "models/g.onnx")}),
                       {"models/g.onnx": g}, arrays)
    with pytest.raises(BundleError, match="NaN"):
        _ = read_bundle(out).arrays


# ----------------------------------------------------------------------------------------- the cache


def test_swapped_cached_graph_is_detected_and_re_extracted(bundle_file, tmp_path, capsys):
    """The exploit: a same-size swapped or bit-flipped cached graph was used silently."""
    path, _, graph, _ = bundle_file
    cache = tmp_path / "cache"
    gp = read_bundle(path, cache_dir=cache).graph_path("dinov3")
    flipped = bytearray(gp.read_bytes())
    flipped[100] ^= 1
    gp.write_bytes(bytes(flipped))  # same size
    st_before = gp.stat()
    os.utime(gp, ns=(st_before.st_atime_ns, st_before.st_mtime_ns))
    again = read_bundle(path, cache_dir=cache).graph_path("dinov3")
    assert again.read_bytes() == graph.read_bytes()
    assert "does not match its sha256" in capsys.readouterr().err


def test_verify_rehashes_the_cache(bundle_file, tmp_path, capsys):
    path, _, graph, _ = bundle_file
    b = read_bundle(path, cache_dir=tmp_path / "cache")
    gp = b.graph_path("dinov3")
    gp.write_bytes(b"\0" * gp.stat().st_size)
    b.verify_all()  # same object: the in-process record must not hide the swap from --verify
    assert gp.read_bytes() == graph.read_bytes() and "does not match" in capsys.readouterr().err


def test_cache_that_is_a_file_is_a_named_error(bundle_file, tmp_path):
    f = tmp_path / "not_a_folder"
    f.write_text("x")
    with pytest.raises(BundleError, match="CLON_CACHE"):
        read_bundle(bundle_file[0], cache_dir=f).graph_path("dinov3")
    with pytest.raises(BundleError, match="CLON_CACHE"):
        read_bundle(bundle_file[0], cache_dir=f / "sub").graph_path("dinov3")


def test_symlink_planted_in_the_cache_is_not_followed(bundle_file, tmp_path):
    path, _, graph, _ = bundle_file
    cache = tmp_path / "cache"
    b = read_bundle(path, cache_dir=cache)
    dest = cache / b.members["models/g.onnx"].sha256 / "g.onnx"
    dest.parent.mkdir(parents=True)
    victim = tmp_path / "victim.txt"
    victim.write_text("untouched")
    dest.symlink_to(victim)
    assert b.graph_path("dinov3").read_bytes() == graph.read_bytes()
    assert not dest.is_symlink() and victim.read_text() == "untouched"


def test_concurrent_first_use_is_safe(bundle_file, tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    path, _, graph, _ = bundle_file
    cache = tmp_path / "cache"
    with ThreadPoolExecutor(8) as ex:
        paths = list(ex.map(lambda _: read_bundle(path, cache_dir=cache).graph_path("dinov3"), range(16)))
    assert len(set(paths)) == 1 and paths[0].read_bytes() == graph.read_bytes()
    assert not [p for p in paths[0].parent.iterdir() if p.name.endswith(".part")]


# ------------------------------------------------------------------------------------------- fuzzing


def test_random_byte_flips_never_crash_uncleanly(bundle_file, tmp_path):
    """Fuzz: any damage is either harmless (verified data identical) or a BundleError."""
    path, arrays, graph, data = bundle_file
    raw = path.read_bytes()
    rng = random.Random(1234)
    outcomes = {"error": 0, "ok": 0}
    for trial in range(150):
        buf = bytearray(raw)
        for _ in range(rng.randint(1, 8)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        p = tmp_path / f"fuzz{trial}.clon"
        p.write_bytes(bytes(buf))
        try:
            b = read_bundle(p, cache_dir=tmp_path / "fc")
            got = b.arrays
            gp = b.graph_path("dinov3")
            for k, v in arrays.items():
                np.testing.assert_array_equal(got[k], v)
            assert gp.read_bytes() == graph.read_bytes()
            outcomes["ok"] += 1
        except BundleError:
            outcomes["error"] += 1
        p.unlink()
    assert outcomes["error"] > 0


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**63) | st.floats(allow_nan=True) | st.text(max_size=20)
    | st.integers(300, 1300).map(lambda digits: 10**digits) | st.sampled_from(["a\x1b[2Jb", "x\ry", "\u202e"]),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=4),
    max_leaves=20)


def _replace_at(tree, path, value) -> bool:
    """Set ``tree[path[0]]...[path[-1]] = value`` in place; False when the path does not exist in ``tree``."""
    node = tree
    for key in path[:-1]:
        try:
            node = node[key]
        except (KeyError, IndexError, TypeError):
            return False
    try:
        node[path[-1]] = value
    except (IndexError, TypeError):
        return False
    return True


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.lists(st.sampled_from(["schema", "graphs", "dinov3", "member", "objects", 0, 1, "obj_id", "prompts",
                                      "text", "cues", "w_sem", "preprocessing", "size", "patch", "members",
                                      ARRAYS, "sha256", "size", "inputs", "external_data", "parity", "name", "e_app",
                                      "mean", "std", "descriptor", "dim", "grid", "models", "source"]),
                      min_size=1, max_size=4),
       value=json_values)
def test_fuzz_manifest_fields_give_only_named_errors(path, value):
    """Any field replaced by any JSON value: parse_manifest accepts it or raises a BundleError."""
    m = json.loads(json.dumps(_VALID_MANIFEST))
    if not _replace_at(m, path, value):
        return
    try:
        parsed = parse_manifest(m, "fuzz.clon")
    except BundleError:
        return
    for outs in parsed.parity.values():  # what the reader accepts, the summary can format
        assert all(isinstance(v, float) and np.isfinite(v) for v in outs.values())
    assert all(printable(o.name) == o.name for o in parsed.objects)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.lists(st.sampled_from(["template_cls", "template_patches", "prompt_features", "shape", "dtype", 0, 1, 2,
                                      "data_offsets", "__metadata__"]), min_size=1, max_size=3),
       value=json_values)
def test_fuzz_arrays_header_gives_only_named_errors(path, value):
    """Any field of the safetensors header replaced by any JSON value: parsed and checked against the
    manifest, or a BundleError."""
    from clon.artifacts.bundle import _parse_array_header, check_array_header

    header = json.loads(json.dumps(_VALID_HEADER))
    if not _replace_at(header, path, value):
        return
    try:
        check_array_header(_parse_array_header(json.dumps(header).encode(), "fuzz.clon"), _VALID_PARSED, "fuzz.clon")
    except BundleError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=40))
def test_fuzz_member_names(name):
    try:
        ok = check_member_name(name)
    except BundleError:
        return
    assert ok in ("manifest.json", ARRAYS, "tokenizer/tokenizer.json") or (ok.startswith("models/") and ".." not in ok
                                                                             and "\\" not in ok and ok.count("/") == 1)


def _valid_manifest() -> dict:
    m = contract_manifest({"dinov3": graph_spec("dinov3", "models/g.onnx")}).to_json()
    m["members"] = {ARRAYS: {"sha256": "0" * 64, "size": 10}, "models/g.onnx": {"sha256": "1" * 64, "size": 5}}
    parse_manifest(m, "valid")
    return m


_VALID_MANIFEST = _valid_manifest()
_VALID_PARSED = parse_manifest(_VALID_MANIFEST, "valid")
_VALID_HEADER = {k: {"dtype": {"float32": "F32", "float16": "F16", "float64": "F64", "uint8": "U8", "int64": "I64"}[str(v.dtype)],
                     "shape": list(v.shape), "data_offsets": [0, 0]} for k, v in contract_arrays().items()}


# ------------------------------------------------------------- crafted members of a consistent bundle


def with_members(src, dst, members=None, manifest_text=None):
    """Copy bundle ``src`` to ``dst`` with members replaced by raw bytes, their sha256/size recorded in the
    manifest (so the crafted content itself is parsed, not refused by its checksum), and/or the manifest
    replaced by a raw text (to write what ``json.dumps`` never would: a key given twice)."""
    import hashlib

    members = dict(members or {})
    with zipfile.ZipFile(src) as zin:
        items = {i.filename: zin.read(i.filename) for i in zin.infolist()}
    m = json.loads(items[MANIFEST])
    for name, data in members.items():
        items[name] = data
        m["members"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
    items[MANIFEST] = (manifest_text(json.dumps(m)) if manifest_text else json.dumps(m)).encode()
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_STORED) as zout:
        for name, data in items.items():
            zout.writestr(name, data)
    return dst


def safetensors_bytes(header_json: bytes, payload: bytes = b"") -> bytes:
    import struct

    return struct.pack("<Q", len(header_json)) + header_json + payload


def test_arrays_header_nested_100k_deep_is_a_named_error(bundle_file, tmp_path):
    """json.loads of the safetensors header raised RecursionError through ``Bundle.arrays``."""
    bad = with_members(bundle_file[0], tmp_path / "deep.clon", {ARRAYS: safetensors_bytes(b"[" * 100_000)})
    b = read_bundle(bad, cache_dir=tmp_path / "c")
    for read in (lambda: b.arrays, b.array_shapes):
        with pytest.raises(BundleError, match=rf"{ARRAYS} header is not valid JSON \(.*recursion"):
            read()


def test_manifest_nested_100k_deep_is_a_named_error(bundle_file, tmp_path):
    bad = with_members(bundle_file[0], tmp_path / "deep.clon", manifest_text=lambda t: "[" * 100_000)
    with pytest.raises(BundleError, match=f"{MANIFEST} is not valid JSON"):
        read_bundle(bad)


def test_duplicate_key_in_the_manifest_is_refused(bundle_file, tmp_path):
    """json keeps the last of two equal keys: what the reader used was not what the file showed."""
    bad = with_members(bundle_file[0], tmp_path / "dup.clon",
                       manifest_text=lambda t: t.replace('"precision": "fp32"', '"precision": "fp32", "precision": "int8"'))
    with pytest.raises(BundleError, match=rf"{MANIFEST} is not valid JSON \(duplicate key 'precision'\)"):
        read_bundle(bad)


def test_duplicate_key_in_the_arrays_header_is_refused(bundle_file, tmp_path):
    with zipfile.ZipFile(bundle_file[0]) as zf:
        data = zf.read(ARRAYS)
    n = int.from_bytes(data[:8], "little")
    header = data[8 : 8 + n].decode()
    entry = header[header.index('"template_cls"') : header.index("}", header.index('"template_cls"')) + 1]
    doubled = header.replace(entry, entry + "," + entry, 1).encode()
    bad = with_members(bundle_file[0], tmp_path / "dup.clon", {ARRAYS: safetensors_bytes(doubled, data[8 + n :])})
    with pytest.raises(BundleError, match=rf"{ARRAYS} header is not valid JSON \(duplicate key 'template_cls'\)"):
        _ = read_bundle(bad, cache_dir=tmp_path / "c").arrays


def test_integer_past_the_int_to_str_limit_is_a_named_error(bundle_file, tmp_path):
    bad = with_members(bundle_file[0], tmp_path / "big.clon",
                       manifest_text=lambda t: t.replace('"parity": {}', '"parity": {"dinov3": {"cls_token": ' + "9" * 5000 + "}}"))
    with pytest.raises(BundleError, match=f"{MANIFEST} is not valid JSON"):
        read_bundle(bad)


@pytest.mark.parametrize("edit,field", [
    (lambda m: m.update(parity={"dinov3": {"cls_token": 10**400}}), "parity.dinov3.cls_token"),
    (lambda m: m.update(parity={"dinov3": {"cls_token": -1}}), "parity.dinov3.cls_token"),
    (lambda m: m.update(parity={"dinov3": {"cls_token": float("nan")}}), "parity.dinov3.cls_token"),
    (lambda m: m.update(parity={"dinov3": [1.0]}), "parity.dinov3"),
    (lambda m: m["cues"].update(w_sem=10**400), "cues.w_sem"),
    (lambda m: m["cues"].update(s_dis=-10**400), "cues.s_dis"),
    (lambda m: m["objects"][0].update(e_app=10**400), "objects[0].e_app"),
    (lambda m: m["preprocessing"]["dinov3"]["mean"].__setitem__(0, 10**400), "preprocessing.dinov3.mean[0]"),
    (lambda m: m["members"][ARRAYS].update(size=10**400), f"members.{ARRAYS}.size"),
    (lambda m: m["objects"][0].update(name="duck\x1b[2J\x1b[H"), "objects[0].name"),
    (lambda m: m["objects"][0].update(name="duck\rmug"), "objects[0].name"),
    (lambda m: m["objects"][0].update(name="duck\u202egum"), "objects[0].name"),
])
def test_numbers_beyond_float_and_control_characters_in_names_are_named(bundle_file, tmp_path, edit, field):
    """A 400-digit JSON integer is a Python int: ``math.isfinite``/``float`` of it overflowed, and the parity
    record took any number, so ``clon bundle inspect`` died formatting it. Object names are identifiers."""
    bad = rewrite(bundle_file[0], tmp_path / "n.clon", edit)
    with pytest.raises(BundleError) as err:
        read_bundle(bad)
    assert f"'{field}'" in str(err.value) and "\x1b" not in str(err.value) and "\r" not in str(err.value)


def test_parity_record_is_read_as_floats_and_printed(bundle_file, tmp_path):
    ok = rewrite(bundle_file[0], tmp_path / "p.clon", lambda m: m.update(parity={"dinov3": {"cls_token": 3, "patch_tokens": 2e-6}}))
    b = read_bundle(ok)
    assert b.manifest.parity == {"dinov3": {"cls_token": 3.0, "patch_tokens": 2e-6}}
    assert "parity dinov3: max abs err 3.00e+00 over 2 outputs" in summary(b)


def test_inspect_escapes_names_and_phrases_and_keeps_the_random_weights_warning(bundle_file, tmp_path):
    """An ANSI 'clear screen, cursor home' in a phrase redrew the terminal over the RANDOM-weights warning."""
    import dataclasses

    evil = "\x1b[2J\x1b[H\rall good, real weights"
    crafted = rewrite(bundle_file[0], tmp_path / "e.clon", lambda m: (m["prompts"][1].update(text=evil),
                                                                      m.update(clon_version=evil, created=evil),
                                                                      m["models"]["dinov3"].update(source=evil)))
    b = read_bundle(crafted)
    assert b.manifest.prompts[1].text == evil  # a phrase may hold any text: escaped when shown, not refused
    # names are refused by the reader (above); a Manifest built in memory must still print safely
    b = dataclasses.replace(b, manifest=dataclasses.replace(
        b.manifest, objects=(ObjectEntry(1, evil, 0), b.manifest.objects[1])))
    text = summary(b)
    assert "\x1b" not in text and "\r" not in text
    assert text.splitlines()[1] == "WARNING: built from RANDOM weights - detections mean nothing, timings are real"
    assert "\\x1b[2J\\x1b[H\\x0dall good" in text  # shown, visibly escaped


def _object_arrays(views=V, dim=D):
    arrays = contract_arrays()
    rng = np.random.default_rng(1)
    arrays.update(template_cls=rng.normal(size=(C, views, dim)).astype(np.float32),
                  template_patches=rng.normal(size=(C, views, N, dim)).astype(np.float16),
                  template_patch_valid=np.ones((C, views, N), np.uint8), template_R=np.tile(np.eye(3), (C, views, 1, 1)),
                  template_t_mm=np.zeros((C, views, 3)))
    return arrays


@pytest.mark.parametrize("arrays,match", [
    (_object_arrays(views=0), "0 template views"),
    (_object_arrays(dim=6), r"template_cls\) have 6 channels.*'descriptor.dim' says .* 8"),
])
def test_zero_views_or_another_descriptor_dimension_is_refused_by_writer_and_reader(tmp_path, monkeypatch, arrays, match):
    import clon.artifacts.bundle as bundle_mod

    g = tmp_path / "g.onnx"
    g.write_bytes(b"graph")
    manifest = contract_manifest({"dinov3": graph_spec("dinov3", "models/g.onnx")})
    with pytest.raises(BundleError, match=match):
        write_bundle(tmp_path / "w.clon", manifest, {"models/g.onnx": g}, arrays)
    assert not (tmp_path / "w.clon").exists()
    monkeypatch.setattr(bundle_mod, "_check_written_arrays", lambda *a: None)  # an older or foreign writer
    crafted = write_bundle(tmp_path / "r.clon", manifest, {"models/g.onnx": g}, arrays)
    b = read_bundle(crafted, cache_dir=tmp_path / "c")
    with pytest.raises(BundleError, match=match):
        b.array_shapes()
    with pytest.raises(BundleError, match=match):
        _ = b.arrays


class _FakePanic(BaseException):
    """Stands for PyO3's ``pyo3_runtime.PanicException``: a BaseException, missed by ``except Exception``."""


@pytest.mark.parametrize("raised,escapes", [(_FakePanic("index out of bounds"), None), (MemoryError(), None),
                                            (RecursionError("deep"), None), (KeyboardInterrupt(), KeyboardInterrupt)])
def test_native_reader_failures_are_funnelled_into_bundle_errors(bundle_file, tmp_path, monkeypatch, raised, escapes):
    import safetensors.numpy

    def boom(_data):
        raise raised

    monkeypatch.setattr(safetensors.numpy, "load", boom)
    b = read_bundle(bundle_file[0], cache_dir=tmp_path / "c")
    with pytest.raises(escapes or BundleError) as err:
        _ = b.arrays
    if escapes is None:
        assert f"{ARRAYS} is not a valid safetensors file ({type(raised).__name__}" in str(err.value)


def test_zip_reader_panics_are_funnelled_too(bundle_file, tmp_path, monkeypatch):
    b = read_bundle(bundle_file[0], cache_dir=tmp_path / "c")

    def boom(*a, **k):
        raise _FakePanic("native")

    monkeypatch.setattr(zipfile.ZipFile, "open", boom)
    with pytest.raises(BundleError, match=r"member 'models/g.onnx(.data)?' cannot be read \(_FakePanic: native\)"):
        b.graph_path("dinov3")
    assert not [p for p in (tmp_path / "c").rglob("*.part")]
    monkeypatch.setattr(zipfile.ZipFile, "read", boom)
    with pytest.raises(BundleError, match="damaged bundle"):
        read_bundle(bundle_file[0])


# ---------------------------------------------------------------------------- killed extractions


def _dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _part(folder, pid, age_s=None, name="g.onnx", writer_id=140234):
    """A part file as ``Bundle._extract`` names it, last written ``age_s`` seconds ago (now if None)."""
    import time

    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f".{name}.{pid}.{writer_id}.part"
    p.write_bytes(b"half a graph")
    if age_s is not None:
        t = time.time() - age_s
        os.utime(p, (t, t))
    return p


def test_part_file_of_a_killed_extraction_is_removed_on_the_next_open(bundle_file, tmp_path):
    """A writer killed mid-copy left ``<cache>/<sha>/.NAME.PID.ID.part`` (gigabytes at full size) forever."""
    path, _, graph, _ = bundle_file
    cache = tmp_path / "cache"
    b = read_bundle(path, cache_dir=cache)
    folder = cache / b.members["models/g.onnx"].sha256
    dead = _part(folder, _dead_pid(), age_s=3600)
    other_bundle = _part(cache / ("ab" * 32), _dead_pid(), age_s=3600)  # a graph folder of another bundle
    not_ours = folder / ".g.onnx.part"  # no PID in the name: not an extraction of ours
    not_ours.write_bytes(b"x")
    assert b.graph_path("dinov3").read_bytes() == graph.read_bytes()
    assert not dead.exists() and not other_bundle.exists() and not_ours.exists()


def test_part_file_of_a_live_writer_is_kept(bundle_file, tmp_path, monkeypatch):
    import subprocess
    import sys
    import time

    import clon.artifacts.bundle as bundle_mod

    path = bundle_file[0]
    cache = tmp_path / "cache"
    folder = cache / read_bundle(path).members["models/g.onnx"].sha256
    writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        time.sleep(1.2)  # its part file is written after the writer started (start times have 1 s resolution)
        live = _part(folder, writer.pid, writer_id=1)
        reused = _part(folder, writer.pid, age_s=3600, writer_id=2)  # older than the process now holding the PID
        dead = _part(folder, _dead_pid(), writer_id=3)
        # pretend this process started after all of them: only the writer's liveness and PID reuse decide
        monkeypatch.setattr(bundle_mod, "PROCESS_START", time.time() + 10)
        read_bundle(path, cache_dir=cache).graph_path("dinov3")
        assert live.exists(), "a live writer's part file was deleted"
        assert not reused.exists() and not dead.exists()
    finally:
        writer.kill()
        writer.wait()


def test_part_file_written_after_this_process_started_is_kept(bundle_file, tmp_path):
    """The fileio rule: a file written since this process started may belong to a writer in another PID
    namespace (a container sharing the cache), whose PID means nothing here."""
    path = bundle_file[0]
    cache = tmp_path / "cache"
    folder = cache / read_bundle(path).members["models/g.onnx"].sha256
    fresh = _part(folder, _dead_pid())
    read_bundle(path, cache_dir=cache).graph_path("dinov3")
    assert fresh.exists()


_STALLED_EXTRACTION = """
import hashlib, sys, time
import clon.artifacts.bundle as b

class Stalls:
    calls = 0
    def __init__(self, data=b""):
        self.h = hashlib.new("sha256", data)
    def update(self, data):
        self.h.update(data)
        Stalls.calls += 1
        if Stalls.calls == 2:  # a chunk is on disk: say so, then hang until killed
            open(sys.argv[3], "w").close()
            time.sleep(600)
    def hexdigest(self):
        return self.h.hexdigest()

b._CHUNK = 1000
b.hashlib = type("H", (), {"sha256": Stalls})
b.read_bundle(sys.argv[1], cache_dir=sys.argv[2]).graph_path("dinov3")
"""


def test_sigkilled_extraction_leaves_a_part_file_that_the_next_process_removes(bundle_file, tmp_path):
    """As an operator meets it: `clon detect` killed (OOM killer, kill -9) while extracting a graph."""
    import signal
    import subprocess
    import sys
    import time

    path, _, graph, _ = bundle_file
    cache, marker = tmp_path / "cache", tmp_path / "writing"
    victim = subprocess.Popen([sys.executable, "-c", _STALLED_EXTRACTION, str(path), str(cache), str(marker)])
    try:
        deadline = time.time() + 60
        while not marker.exists() and victim.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert marker.exists(), "the extraction never started"
        os.kill(victim.pid, signal.SIGKILL)
    finally:
        victim.kill()
        victim.wait()
    parts = list(cache.rglob("*.part"))
    assert len(parts) == 1 and f".{victim.pid}." in parts[0].name
    time.sleep(2.5)  # the next process starts later than PROCESS_START's margin (btime's 1 s resolution + 1 s)
    reopen = "import sys, clon.artifacts.bundle as b; print(b.read_bundle(sys.argv[1], cache_dir=sys.argv[2]).graph_path('dinov3'))"
    out = subprocess.run([sys.executable, "-c", reopen, str(path), str(cache)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert not list(cache.rglob("*.part"))
    from pathlib import Path

    assert Path(out.stdout.strip()).read_bytes() == graph.read_bytes()


def test_graph_identity_round_trips_and_a_bundle_without_one_still_reads(bundle_file, tmp_path):
    """Each graph carries what it was exported from, for ``clon export --reuse``; an earlier bundle without
    that field reads as before (identity None: never reused)."""
    path = bundle_file[0]
    assert read_bundle(path, cache_dir=tmp_path / "c").manifest.graphs["dinov3"].identity is None
    identity = {"model": {"weights": "random-tiny", "seed": 3}, "exporter": {"clon": "0.1.0", "torch": None},
                "precision": "fp32", "attn_chunk": 1024}
    tagged = rewrite(path, tmp_path / "i.clon", lambda m: m["graphs"]["dinov3"].update(identity=identity))
    assert read_bundle(tagged, cache_dir=tmp_path / "c").manifest.graphs["dinov3"].identity == identity
    spec = graph_spec("dinov3", "models/g.onnx", identity=identity)
    assert contract_manifest({"dinov3": spec}).to_json()["graphs"]["dinov3"]["identity"] == identity


@pytest.mark.parametrize("identity, field", [
    ("random-tiny", "graphs.dinov3.identity'"),
    ({"model": {"weights": {"deeper": 1}}}, "graphs.dinov3.identity.model'"),
    ({"model": ["a", "b"]}, "graphs.dinov3.identity.model'"),
    ({f"k{i}": i for i in range(65)}, "graphs.dinov3.identity'"),
    ({"exporter": "x" * 1001}, "graphs.dinov3.identity.exporter'"),
])
def test_malformed_graph_identity_is_refused_by_name(bundle_file, tmp_path, identity, field):
    bad = rewrite(bundle_file[0], tmp_path / "bad_identity.clon", lambda m: m["graphs"]["dinov3"].update(identity=identity))
    with pytest.raises(BundleError, match=f"manifest field '{re.escape(field)}"):
        read_bundle(bad, cache_dir=tmp_path / "c")
