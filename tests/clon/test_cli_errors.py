"""Bad output paths, bad flag values and broken pipes end in one named line, never a traceback.

Each CLI case runs ``clon.cli.main`` in-process and checks the exit code 2 and the ``clon: error:`` line;
the paths are checked before any bundle or model is loaded, so no bundle is needed (a missing one would
otherwise be the error reported). Tests run as root, so "cannot be written" means "the parent is a file".
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clon import fileio
from clon.cli import main


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


# ------------------------------------------------------------------------------------------ fileio
def test_atomic_write_honours_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        p = fileio.write_text_atomic(tmp_path / "a.json", "{}")
        assert oct(p.stat().st_mode & 0o777) == oct(0o644)
        os.umask(0o077)
        p = fileio.write_bytes_atomic(tmp_path / "b.bin", b"x")
        assert oct(p.stat().st_mode & 0o777) == oct(0o600)
    finally:
        os.umask(old)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.json", "b.bin"]


def test_atomic_output_helper_replaces_only_on_success(tmp_path):
    target = tmp_path / "t.bin"
    with pytest.raises(RuntimeError):
        with fileio.atomic_output(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []
    with fileio.atomic_output(target) as tmp:
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole"


def test_atomic_write_names_a_folder_or_a_file_in_the_way(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("")
    with pytest.raises(fileio.FileWriteError, match="it is a folder, expected a file path"):
        fileio.write_text_atomic(tmp_path / "d", "x")
    with pytest.raises(fileio.FileWriteError, match=r"f is a file, not a folder"):
        fileio.write_text_atomic(tmp_path / "f" / "x.json", "x")
    with pytest.raises(OSError):  # still an OSError for callers that catch those
        fileio.write_text_atomic(tmp_path / "f" / "x.json", "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "f"]


def _stale(path: Path) -> Path:
    path.write_bytes(b"left by a killed run")
    t = fileio.PROCESS_START - 60
    os.utime(path, (t, t))
    return path


def test_stale_temps_of_the_target_are_removed_on_the_next_write(tmp_path):
    old = _stale(tmp_path / ".r.json.abcd_123.tmp")
    old_arrays = _stale(tmp_path / ".r.json.zzzz9999.tmp.arrays")
    other_target = _stale(tmp_path / ".s.json.abcd_123.tmp")
    live = tmp_path / ".r.json.k3k3k3k3.tmp"
    live.write_bytes(b"another writer, now")  # newer than this process: not ours to delete
    not_ours = _stale(tmp_path / ".r.json.tmp")
    fileio.write_text_atomic(tmp_path / "r.json", "{}")
    assert not old.exists() and not old_arrays.exists()
    assert other_target.exists() and live.exists() and not_ours.exists()
    assert fileio.remove_stale_temps(tmp_path) == [other_target]


def test_eval_work_folder_drops_stale_temps_at_start(tmp_path):
    from clon.benchmarks.eval import scaleout

    work = tmp_path / "work"
    work.mkdir()
    stale = _stale(work / ".000000_000001.json.a1b2c3d4.tmp")
    scaleout.claim_work(work, scaleout.RunSpec(dataset=str(tmp_path), factory="x:y"))
    assert not stale.exists() and (work / "run.json").is_file()


# ------------------------------------------------------------------------------------------ detect
@pytest.fixture
def image(tmp_path):
    import cv2

    p = tmp_path / "img.png"
    cv2.imwrite(str(p), np.zeros((8, 8, 3), np.uint8))
    return p


def test_detect_out_is_a_folder(image, tmp_path, capsys):
    (tmp_path / "res").mkdir()
    rc = main(["detect", str(image), "--bundle", str(tmp_path / "no.clon"), "--out", str(tmp_path / "res")])
    assert rc == 2 and "--out" in (err := _err(capsys)) and "is a folder, expected a file path" in err


def test_detect_out_under_a_file(image, tmp_path, capsys):
    (tmp_path / "f").write_text("")
    rc = main(["detect", str(image), "--bundle", str(tmp_path / "no.clon"), "--out", str(tmp_path / "f" / "r.json")])
    assert rc == 2 and f"{tmp_path / 'f'} is a file, not a folder" in _err(capsys)


def test_detect_viz_is_a_file(image, tmp_path, capsys):
    (tmp_path / "viz.png").write_text("")
    rc = main(["detect", str(image), "--bundle", str(tmp_path / "no.clon"), "--out", str(tmp_path / "r.json"),
               "--viz", str(tmp_path / "viz.png")])
    assert rc == 2 and "--viz" in (err := _err(capsys)) and "is a file, expected a folder" in err


def test_detect_add_prompt_needs_an_integer_object_id(image, tmp_path, capsys):
    rc = main(["detect", str(image), "--bundle", str(tmp_path / "no.clon"), "--out", str(tmp_path / "r.json"),
               "--add-prompt", "red=abc"])
    err = _err(capsys)
    assert rc == 2 and "--add-prompt 'red=abc'" in err and "TEXT=OBJ_ID" in err and "'abc'" in err


def test_parse_add_prompt():
    from clon.runtime.cli import PromptSpecError, parse_add_prompt

    assert parse_add_prompt("red mug=3") == ("red mug", 3)
    assert parse_add_prompt(" red mug ") == ("red mug", -1)
    assert parse_add_prompt("a=b=-1") == ("a=b", -1)
    with pytest.raises(PromptSpecError, match="the phrase is empty"):
        parse_add_prompt("=3")


def _object_set(folder: Path, finished: bool = True) -> Path:
    """A folder that looks like ``clon onboard --out`` wrote it (its marker, or only an object folder)."""
    (folder / "obj_000001").mkdir(parents=True)
    if finished:
        (folder / "manifest.json").write_text('{"format": "clon-object-set", "schema": 2, "objects": []}')
    return folder


def test_detect_bundle_that_is_an_object_set_names_clon_export(image, tmp_path, capsys):
    objects = _object_set(tmp_path / "objects")
    rc = main(["detect", str(image), "--bundle", str(objects), "--out", str(tmp_path / "d.json")])
    err = _err(capsys)
    assert rc == 2 and "that is an object set folder" in err and f"`clon export {objects} --random-tiny --out " \
        f"{tmp_path / 'objects.clon'}`" in err and "does not exist or is not a file" not in err
    half = _object_set(tmp_path / "half", finished=False)
    assert main(["detect", str(image), "--bundle", str(half), "--out", str(tmp_path / "d.json")]) == 2
    assert "unfinished object set folder" in (err := _err(capsys)) and "clon onboard MODELS --out" in err
    (tmp_path / "empty").mkdir()
    assert main(["serve", "--bundle", str(tmp_path / "empty"), "--port", "0"]) == 2
    assert "is a folder, expected a bundle file (.clon) written by `clon export`" in _err(capsys)


# ------------------------------------------------------------------------- eval / onboard / export
def test_eval_out_is_a_file(tmp_path, capsys):
    (tmp_path / "out").write_text("")
    rc = main(["eval", "--dataset", str(tmp_path / "ds"), "--results", str(tmp_path / "r.json"), "--out", str(tmp_path / "out")])
    assert rc == 2 and "--out" in (err := _err(capsys)) and "is a file, expected a folder" in err


def test_onboard_out_is_a_file(tmp_path, capsys):
    (tmp_path / "set").write_text("")
    for extra in (["--sample", "pybullet"], [str(tmp_path / "m.ply")]):
        rc = main(["onboard", *extra, "--out", str(tmp_path / "set")])
        assert rc == 2 and "is a file, expected a folder" in _err(capsys)


def test_export_out_is_a_folder_or_under_a_file(tmp_path, capsys):
    (tmp_path / "b.clon").mkdir()
    (tmp_path / "f").write_text("")
    assert main(["export", str(tmp_path), "--random-tiny", "--out", str(tmp_path / "b.clon")]) == 2
    assert "--out" in (err := _err(capsys)) and "is a folder" in err
    assert main(["export", str(tmp_path), "--random-tiny", "--out", str(tmp_path / "f" / "b.clon")]) == 2
    assert "is a file, not a folder" in _err(capsys)


def test_export_of_a_mesh_or_a_missing_set_names_clon_onboard(tmp_path, capsys):
    mesh = tmp_path / "mesh.ply"
    mesh.write_text("ply\n")
    assert main(["export", str(mesh), "--random-tiny", "--out", str(tmp_path / "x.clon")]) == 2
    err = _err(capsys)
    assert f"{mesh} is a mesh file, not an object set folder" in err and f"`clon onboard {mesh} --out objects/`" in err
    assert main(["export", str(tmp_path / "nope"), "--random-tiny", "--out", str(tmp_path / "x.clon")]) == 2
    err = _err(capsys)
    assert "object set folder not found" in err and f"`clon onboard MODELS --out {tmp_path / 'nope'}`" in err
    models = tmp_path / "models"
    models.mkdir()
    (models / "models_info.json").write_text("{}")
    assert main(["export", str(models), "--random-tiny", "--out", str(tmp_path / "x.clon")]) == 2
    assert "is a BOP models folder, not an object set folder" in _err(capsys)
    assert not (tmp_path / "x.clon").exists()


@pytest.mark.parametrize("size, units, hint", [(0.2, "mm", "pass --units m"), (2000.0, "m", "pass --units mm")])
def test_onboard_refuses_an_implausible_object_size(tmp_path, capsys, size, units, hint):
    import trimesh

    mesh = tmp_path / "box.ply"
    trimesh.creation.box(extents=(size, size, size)).export(mesh)
    assert main(["onboard", str(mesh), "--units", units, "--out", str(tmp_path / "o")]) == 2
    err = _err(capsys)
    assert err.startswith("clon: error: object 1 'box'") and "outside the plausible 1 mm - 5 m" in err and hint in err
    assert f"diameter {size * 3 ** 0.5 * (1000 if units == 'm' else 1):g} mm with --units {units}" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o" / "manifest.json").exists()


def test_onboard_plausible_object_size_does_not_warn(tmp_path, capsys):
    import trimesh

    mesh = tmp_path / "box.ply"
    trimesh.creation.box(extents=(50, 50, 50)).export(mesh)
    assert main(["onboard", str(mesh), "--vlm", "nope:x", "--out", str(tmp_path / "o")]) == 2
    assert "warning" not in _err(capsys)


# ------------------------------------------------------------------------------------- broken pipe
def test_bundle_inspect_json_into_head_exits_quietly(tmp_path):
    from clon.export.toy_bundle import minimal_bundle

    # a manifest larger than a pipe's buffer, so the writer is still writing when head has gone
    bundle = minimal_bundle(tmp_path / "b.clon", extra_manifest={"padding": ["x" * 100] * 2000}, work_dir=tmp_path)
    r = subprocess.run(["bash", "-c", 'set -o pipefail; "$0" -m clon bundle inspect --json "$1" | head -c1',
                        sys.executable, str(bundle)], capture_output=True, text=True, timeout=120)
    assert r.stdout == "{"
    assert r.stderr == "", r.stderr
    assert r.returncode == 141  # 128 + SIGPIPE, as a shell reports for `yes | head`


# ------------------------------------------------------------------------------- bare install
BARE = """
import sys, importlib.abc
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {blocked!r}:
            raise ModuleNotFoundError('No module named ' + repr(name), name=name)
        return None
sys.meta_path.insert(0, _Block())
from clon.cli import main
raise SystemExit(main({argv!r}))
"""


@pytest.mark.parametrize("argv,blocked,extra", [
    (["export", "objects", "--random-tiny", "--out", "x.clon"], ("torch", "transformers", "onnx"), "offline"),
    (["onboard", "m/cube.ply", "--out", "o"], ("trimesh", "pyrender", "torch"), "offline"),
])
def test_bare_install_names_the_missing_extra(tmp_path, argv, blocked, extra):
    """Without the offline extra an offline command says which extra to install, in one line."""
    (tmp_path / "objects").mkdir()
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "cube.ply").write_text("ply\n")
    r = subprocess.run([sys.executable, "-c", BARE.format(blocked=blocked, argv=argv)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert f"pip install 'clon[{extra}]'" in r.stderr and len(r.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------------- numeric option bounds
_MAXT = 4 * (os.cpu_count() or 1)
_DETECT = ["detect", "img.png", "--bundle", "b.clon", "--out", "r.json"]
_SERVE = ["serve", "--bundle", "b.clon"]
_EVAL = ["eval", "--dataset", "ds"]
_BAD_OPTIONS = [
    *[(_DETECT, "--threads", v) for v in ("0", "-1", str(_MAXT + 1), "100000", "nan", "1.5", "9" * 400)],
    *[(_DETECT, "--limit", v) for v in ("0", "-1")],
    *[(_DETECT, "--depth-scale", v) for v in ("nan", "inf", "0", "-1", "1e300")],
    *[(_DETECT, "--score-threshold", v) for v in ("nan", "1.5", "-0.1")],
    (_DETECT, "--tau-iou", "nan"), (_DETECT, "--tau-match", "inf"), (_DETECT, "--tau-match", "-nan"),
    (_DETECT, "--chunk-size", "0"), (_DETECT, "--chunk-size", "100000"),
    (_DETECT, "--kept-per-prompt", "0"), (_DETECT, "--kept-per-prompt", "nan"),
    (_DETECT, "--scene-id", "-1"), (_DETECT, "--image-id", "-1"), (_DETECT, "--image-id", "9" * 400),
    *[(_SERVE, "--port", v) for v in ("70000", "65536", "-1", "http")],
    *[(_SERVE, "--max-body-mb", v) for v in ("nan", "inf", "-inf", "0", "-1", "1e9")],
    (_SERVE, "--threads", "100000"),
    (["export", "objects", "--out", "b.clon"], "--seed", "-1"),
    (["export", "objects", "--out", "b.clon"], "--attn-chunk", "-1"),
    (["export", "objects", "--out", "b.clon"], "--parity-tolerance", "nan"),
    (["export", "objects", "--out", "b.clon"], "--parity-tolerance", "0"),
    (["export", "objects", "--out", "b.clon"], "--min-cosine", "2"),
    (["bundle", "check-engine", "b.clon"], "--threads", "100000"),
    (["bundle", "check-engine", "b.clon"], "--score-threshold", "nan"),
    (_EVAL, "--threads", "100000"), (_EVAL, "--workers", "0"), (_EVAL, "--max-images", "0"), (_EVAL, "--max-images", "-1"),
    (["ablate", "--dataset", "ds", "--study", "prompts"], "--threads", "0"),
    (["bench"], "--repeats", "0"), (["bench"], "--warmup", "-1"), (["bench"], "--threads", "100000"),
    (["bench"], "--worker-timeout", "nan"), (["bench"], "--seed", "-1"), (["bench"], "--reference-prompts", "0"),
    (["bench"], "--kept-per-prompt", "inf"), (["micro"], "--repeats", "0"),
    (["synth", "--models", "m", "--out", "o"], "--width", "100000"), (["synth", "--models", "m", "--out", "o"], "--scenes", "0"),
    (["synth", "--models", "m", "--out", "o"], "--distractors", "-1"),
    (["onboard", "m", "--out", "o"], "--distance-mm", "nan"),
    (["demo"], "--scenes", "0"), (["demo"], "--kept-per-prompt", "-1"),
]


@pytest.mark.parametrize("argv, option, value", _BAD_OPTIONS, ids=[f"{a[0]}{o}={v[:12]}" for a, o, v in _BAD_OPTIONS])
def test_numeric_options_out_of_range_exit_2_naming_the_option(argv, option, value, capsys):
    """Old: --threads 100000 grew to 16.7 GB; --max-body-mb 0|-1 served 413 to everything; --max-body-mb nan,
    --port 70000 ended in tracebacks; --limit -1 skipped the last image. Refused now while parsing."""
    with pytest.raises(SystemExit) as exc:
        main([*argv, f"{option}={value}"])  # '=': argparse reads a lone '-nan' as an option
    assert exc.value.code == 2
    err = _err(capsys)
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    assert f"error: argument {option}: expected " in errors[0] and repr(value[:40]) in errors[0]


def test_bounds_accept_the_documented_edges():
    from clon.cli import build_parser

    parse = build_parser().parse_args
    a = parse([*_SERVE, "--port", "0", "--max-body-mb", "0.5", "--threads", str(_MAXT)])
    assert (a.port, a.max_body_mb, a.threads) == (0, 0.5, _MAXT)  # port 0: any free port
    a = parse([*_DETECT, "--limit", "1", "--depth-scale", "0.1", "--tau-match", "0", "--score-threshold", "1"])
    assert (a.limit, a.depth_scale, a.tau_match, a.score_threshold) == (1, 0.1, 0.0, 1.0)
    assert parse(["export", "o", "--out", "b", "--attn-chunk", "0"]).attn_chunk == 0  # 0 = unchunked


def test_eval_local_ray_workers_are_bounded_by_the_cores(tmp_path, capsys):
    rc = main(["eval", "--dataset", str(tmp_path / "ds"), "--ray", "--workers", str(_MAXT + 1), "--out", str(tmp_path / "o")])
    err = _err(capsys)
    assert rc == 2 and err.count("\n") == 1 and f"--workers {_MAXT + 1}: a local Ray cluster runs at most {_MAXT} actors" in err


def test_export_bench_threads_are_bounded(capsys):
    from clon.benchmarks.latency.export_bench import main as export_bench

    with pytest.raises(SystemExit) as exc:
        export_bench(["--threads", "100000"])
    assert exc.value.code == 2 and "argument --threads: expected a thread count from 1 to" in _err(capsys)


# ------------------------------------------------------------------------- crafted bundle manifests
def _crafted_bundle(tmp_path, edit=None, text_edit=None):
    """The smallest valid bundle with its manifest edited as an object (``edit``) or as raw text."""
    import json
    import zipfile

    from clon.export.toy_bundle import minimal_bundle

    src = minimal_bundle(tmp_path / "src.clon", work_dir=tmp_path)
    with zipfile.ZipFile(src) as zin:
        items = {i.filename: zin.read(i.filename) for i in zin.infolist()}
    m = json.loads(items["manifest.json"])
    if edit is not None:
        edit(m)
    text = json.dumps(m)
    items["manifest.json"] = (text_edit(text) if text_edit else text).encode()
    out = tmp_path / "crafted.clon"
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as zout:
        for name, data in items.items():
            zout.writestr(name, data)
    return out


CLEAR_SCREEN = "\x1b[2J\x1b[H"


def test_bundle_inspect_shows_a_crafted_phrase_escaped_under_the_warning(tmp_path, capsys):
    """An ANSI clear-screen in a phrase, printed raw by `clon bundle inspect`, wiped the RANDOM-weights warning."""
    bundle = _crafted_bundle(tmp_path, lambda m: (m["prompts"][0].update(text=CLEAR_SCREEN + "\rreal weights"),
                                                  m["models"]["dinov3"].update(source=CLEAR_SCREEN)))
    assert main(["bundle", "inspect", str(bundle)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\r" not in out
    assert "WARNING: built from RANDOM weights - detections mean nothing, timings are real" in out.splitlines()
    assert "\\x1b[2J\\x1b[H\\x0dreal weights" in out


@pytest.mark.parametrize("edit,text_edit,words", [
    (lambda m: m["objects"][0].update(name="duck" + CLEAR_SCREEN), None, "'objects[0].name': expected a name without control"),
    (None, lambda t: t.replace('"precision": "fp32"', '"precision": "fp32", "precision": "fp16"'),
     "manifest.json is not valid JSON (duplicate key 'precision')"),
    (lambda m: m.update(parity={"dinov3": {"cls_token": 10**400}}), None, "'parity.dinov3.cls_token': expected a finite number"),
    (None, lambda t: "[" * 100_000, "manifest.json is not valid JSON"),
])
def test_bundle_inspect_of_a_crafted_manifest_is_one_line(tmp_path, capsys, edit, text_edit, words):
    bundle = _crafted_bundle(tmp_path, edit, text_edit)
    assert main(["bundle", "inspect", str(bundle)]) == 2
    err = _err(capsys)
    assert words in err and "\x1b" not in err and len(err.strip().splitlines()) == 1, err
