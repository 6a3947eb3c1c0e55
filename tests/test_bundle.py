"""Bundle container: round trip, and every damaged-file case refused with a named BundleError."""

from __future__ import annotations

import json
import random
import zipfile

import numpy as np
import pytest

from clon.artifacts.bundle import ARRAYS, MANIFEST, BundleError, read_bundle, summary, write_bundle


@pytest.fixture()
def bundle_file(tmp_path):
    graph = tmp_path / "g.onnx"
    graph.write_bytes(b"\x08\x07" + bytes(range(256)) * 40)
    data = tmp_path / "g.onnx.data"
    data.write_bytes(np.arange(5000, dtype=np.float32).tobytes())
    tok = tmp_path / "tokenizer.json"
    tok.write_text('{"model": {}}')
    arrays = {
        "prompt_features": np.random.default_rng(0).normal(size=(3, 32, 8)).astype(np.float32),
        "prompt_mask": np.ones((3, 32), np.int64),
        "template_R": np.eye(3)[None].repeat(4, 0),
    }
    manifest = {
        "clon_version": "test",
        "random_weights": True,
        "graphs": {"g": {"member": "models/g.onnx", "external_data": ["models/g.onnx.data"]}},
        "objects": [{"obj_id": 1, "name": "duck", "index": 0}],
        "prompts": [{"text": "object", "obj_id": -1, "rank": -1, "is_colour": False}],
    }
    out = tmp_path / "b.clon"
    write_bundle(out, manifest, {"models/g.onnx": graph, "models/g.onnx.data": data, "tokenizer/tokenizer.json": tok}, arrays)
    return out, arrays, graph, data


def test_round_trip(bundle_file, tmp_path):
    path, arrays, graph, data = bundle_file
    b = read_bundle(path, cache_dir=tmp_path / "cache")
    assert b.random_weights
    for k, v in arrays.items():
        np.testing.assert_array_equal(b.arrays[k], v)
        assert b.arrays[k].dtype == v.dtype
    gp = b.graph_path("g")
    assert gp.read_bytes() == graph.read_bytes()
    assert (gp.parent / "g.onnx.data").read_bytes() == data.read_bytes()  # external data beside its graph
    assert b.member_bytes("tokenizer/tokenizer.json") == b'{"model": {}}'
    # second open reuses the verified extraction
    b2 = read_bundle(path, cache_dir=tmp_path / "cache")
    assert b2.graph_path("g") == gp
    with zipfile.ZipFile(path) as zf:
        assert all(i.compress_type == zipfile.ZIP_STORED for i in zf.infolist())
        m = json.loads(zf.read(MANIFEST))
    assert set(m["members"]) == {ARRAYS, "models/g.onnx", "models/g.onnx.data", "tokenizer/tokenizer.json"}
    text = summary(b)
    assert "RANDOM weights" in text and "duck" in text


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
    marker = bytes(range(256))
    i = raw.find(marker)
    assert i > 0
    raw[i + 10] ^= 0xFF  # flip one byte inside the stored graph member
    bad = tmp_path / "bad.clon"
    bad.write_bytes(bytes(raw))
    b = read_bundle(bad, cache_dir=tmp_path / "c2")
    with pytest.raises(BundleError, match="sha256|cannot be read"):
        b.graph_path("g")


def test_newer_schema_refused(bundle_file, tmp_path):
    path = bundle_file[0]
    newer = tmp_path / "newer.clon"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(newer, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == MANIFEST:
                m = json.loads(data)
                m["schema"] = 99
                data = json.dumps(m).encode()
            zout.writestr(info, data)
    with pytest.raises(BundleError, match="newer"):
        read_bundle(newer)


def test_extra_member_refused(bundle_file, tmp_path):
    path = bundle_file[0]
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("models/evil.onnx", b"x")
    with pytest.raises(BundleError, match="not in the manifest"):
        read_bundle(path)


def test_write_is_atomic_on_missing_member(tmp_path):
    out = tmp_path / "b.clon"
    with pytest.raises(BundleError, match="does not exist"):
        write_bundle(out, {}, {"models/g.onnx": tmp_path / "missing.onnx"}, {})
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_bad_member_name_refused(tmp_path):
    f = tmp_path / "f"
    f.write_bytes(b"1")
    with pytest.raises(BundleError, match="invalid bundle member"):
        write_bundle(tmp_path / "b.clon", {}, {"../escape": f}, {})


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
            b = read_bundle(p, cache_dir=tmp_path / f"fc{trial}")
            got = b.arrays
            gp = b.graph_path("g")
            b.member_bytes("tokenizer/tokenizer.json")
            # whatever survived must be exactly the original content
            for k, v in arrays.items():
                np.testing.assert_array_equal(got[k], v)
            assert gp.read_bytes() == graph.read_bytes()
            outcomes["ok"] += 1
        except BundleError:
            outcomes["error"] += 1
        p.unlink()
    assert outcomes["error"] > 0
