"""``--engine auto``: every candidate is gated on a scene of the bundle's own objects, the fastest that passes
runs, the decision is cached and verified, and an explicit engine that fails the gate is refused by name. A
graph broken in one precision (OpenVINO bf16, noise added to its outputs) is refused and skipped by auto."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clon.runtime import engine_choice as ec
from clon.runtime.gate_scenes import gate_scene, render_view, template_renders

ov = pytest.importorskip("openvino", reason="the 'openvino' extra (pip install openvino) is not installed")

AMX = ("amx_bf16", "avx512_bf16", "avx512f")


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """A descriptor-only bundle (toy 224-px descriptor, 2 objects of 2048 model points at 400 mm) and a fresh cache."""
    from clon.artifacts.bundle import read_bundle
    from clon.artifacts.manifest import ObjectEntry, PromptEntry
    from clon.export.pack import cue_record, write_packed
    from clon.export.toy_bundle import synthetic_object_arrays, toy_dinov3_graph

    monkeypatch.setenv("CLON_CACHE", str(tmp_path / "cache"))
    graph = toy_dinov3_graph(tmp_path / "dinov3.onnx", dim=32)
    arrays = synthetic_object_arrays(2, dim=32, n_patches=196, n_views=3)
    objects = [ObjectEntry(obj_id=i + 1, name=f"object_{i + 1}", index=i) for i in range(2)]
    path = write_packed(tmp_path / "toy.clon", {"dinov3": graph}, None, arrays, objects, [PromptEntry("object")],
                        cue_record(0.5, 0.1, 0.5), model_info={"dinov3": {"source": "toy", "random_weights": True}},
                        preprocessing=None, precision="fp32")
    monkeypatch.setattr(ec, "cpu_flags", lambda cpuinfo=None: AMX)  # bf16 is a candidate on any CPU in these tests
    return read_bundle(path)


@pytest.fixture
def broken_bf16(monkeypatch):
    """OpenVINO's bf16 sessions return their outputs with 20 % noise: a precision that is broken, fp32 untouched."""
    from clon.runtime.openvino_engine import OpenVINOSession

    real = OpenVINOSession.run

    def run(self, output_names, feeds, run_options=None):
        outs = real(self, output_names, feeds, run_options)
        if self.precision != "bf16":
            return outs
        rng = np.random.default_rng(0)
        return [o + 0.2 * np.ptp(o) * rng.standard_normal(o.shape).astype(o.dtype) for o in outs]

    monkeypatch.setattr(OpenVINOSession, "run", run)
    monkeypatch.setattr("clon.runtime.openvino_engine.cpu_has_bf16", lambda: True)


def test_cpu_flags_are_read_from_cpuinfo():
    info = "processor : 0\nflags\t\t: fpu sse avx2 avx512f amx_bf16 amx_tile\nprocessor : 1\nflags : fpu\n"
    assert ec.cpu_flags(info) == ("amx_bf16", "amx_tile", "avx512f", "avx2")
    assert ec.cpu_flags("") == ()


def test_candidates_follow_the_cpu_and_the_bundle(toy):
    versions = {"onnxruntime": "1", "openvino": "2", "clon": "x"}
    names = lambda run: [c["name"] for c in run]  # noqa: E731
    run, skipped = ec.candidates(toy, AMX, versions)
    assert names(run) == ["onnxruntime-fp32", "openvino-fp32", "openvino-bf16"]
    run, skipped = ec.candidates(toy, ("avx2",), versions)
    assert names(run) == ["onnxruntime-fp32", "openvino-fp32"]
    assert any(s["name"] == "openvino-bf16" and "no bf16 matrix units" in s["reason"] for s in skipped)
    run, skipped = ec.candidates(toy, AMX, {**versions, "openvino": None})
    assert names(run) == ["onnxruntime-fp32"] and any("not installed" in s["reason"] for s in skipped)
    assert any(s["name"] == "onnxruntime-int8" for s in skipped)


def test_gate_scene_shows_the_bundles_objects_not_noise(toy):
    renders = template_renders(toy, 4)
    assert len(renders) == 4 and all(mask.sum() > 500 for *_, mask in renders)
    rgb, mask = renders[0][2], renders[0][3]
    assert (rgb[~mask] == 0).all() and rgb[mask].mean() > 40
    scene = gate_scene(toy)
    assert scene.shape == (480, 640, 3) and scene.dtype == np.uint8
    assert np.abs(np.diff(scene.astype(float), axis=1)).mean() < 20  # smooth regions, not white noise (~85)
    assert np.array_equal(scene, gate_scene(toy)) and not np.array_equal(scene, gate_scene(toy, seed=1))
    behind = render_view(np.ones((10, 3)), np.eye(3), np.array([0.0, 0.0, -100.0]), 10.0, np.array([255.0, 0, 0]))
    assert not behind[1].any()  # points behind the camera draw nothing


def test_auto_gates_times_caches_and_picks_a_passing_engine(toy):
    logs = []
    choice = ec.choose(toy, "auto", "auto", 2, log=logs.append)
    assert set(choice["tried"]) == {"onnxruntime-fp32", "openvino-fp32", "openvino-bf16"}
    assert all(t["ok"] for t in choice["tried"].values()) and choice["ok"] and not choice["from_cache"]
    assert all(t["seconds"] > 0 for t in choice["tried"].values())
    fastest = min(choice["tried"], key=lambda n: choice["tried"][n]["seconds"])
    assert choice["name"] == fastest and len([m for m in logs if "engine gate" in m]) == 2
    again = ec.choose(toy, "auto", "auto", 2, log=logs.append)
    assert again["from_cache"] and again["name"] == choice["name"] and len(logs) == 2  # nothing gated again


def test_the_fp32_side_of_the_gate_runs_once_for_every_candidate(toy, monkeypatch):
    """Gating k engines must not run the (slowest) onnxruntime fp32 reference k times."""
    from clon.runtime import engine_check

    opened = []
    real = engine_check.bundle_session

    def counting(bundle, graph, options):
        opened.append((graph, options.engine))
        return real(bundle, graph, options)

    monkeypatch.setattr(engine_check, "bundle_session", counting)
    choice = ec.choose(toy, "auto", "auto", 2, log=lambda m: None)
    assert len([c for c in choice["tried"] if c != "onnxruntime-fp32"]) == 2  # two engines gated
    assert opened.count(("dinov3", "onnxruntime")) == 1 and opened.count(("dinov3", "openvino")) == 2
    results = ec.gated_results(toy, None, 2)["results"]  # the cached record
    seconds_fp32 = {t["seconds_reference"] for n, t in results.items() if n != "onnxruntime-fp32"}
    assert len(seconds_fp32) == 1  # both compared with the same fp32 run
    other = engine_check.Reference(toy, engine_check.SessionOptions(threads=2))
    engine_check.check_engine(toy, engine_check.SessionOptions(threads=2, engine="openvino", compute="fp32"), reference=other)
    engine_check.check_engine(toy, engine_check.SessionOptions(threads=2, engine="openvino", compute="fp32"), seed=1,
                              reference=other)  # another scene: the shared fp32 outputs must not be reused
    assert opened.count(("dinov3", "onnxruntime")) == 3


def test_a_damaged_or_foreign_decision_is_gated_again(toy):
    ec.choose(toy, "auto", "auto", 2, log=lambda m: None)
    key = ec.decision_key(toy, ec.cpu_flags(), ec.engine_versions(), 2)
    path = ec.cache_path(toy, key)
    rec = json.loads(path.read_text())
    assert ec.read_record(path, key) == rec
    rec["results"]["openvino-bf16"]["ok"] = not rec["results"]["openvino-bf16"]["ok"]  # an edit, hash left stale
    path.write_text(json.dumps(rec))
    logs = []
    assert ec.read_record(path, key, logs.append) is None and "does not verify" in logs[0]
    assert ec.read_record(path, {**key, "cpu_flags": ["avx2"]}, logs.append) is None


def test_a_precision_broken_in_one_engine_is_refused_and_skipped_by_auto(toy, broken_bf16):
    with pytest.raises(ec.EngineGateError, match=r"openvino-bf16 FAILED the engine gate .*graph dinov3 output "
                                                 r"(cls_token|patch_tokens): cosine 0\.\d+ .*error .*% of range.*"
                                                 r"--unsafe-skip-engine-gate"):
        ec.choose(toy, "openvino", "bf16", 2, log=lambda m: None)
    choice = ec.choose(toy, "auto", "auto", 2, log=lambda m: None)
    assert choice["name"] != "openvino-bf16" and choice["tried"]["openvino-bf16"]["gate"] == "FAILED"
    assert "cosine" in choice["tried"]["openvino-bf16"]["failure"]
    fp32 = ec.choose(toy, "openvino", "fp32", 2, log=lambda m: None)
    assert fp32["name"] == "openvino-fp32" and fp32["gate"] == "passed"
    unsafe = ec.choose(toy, "openvino", "bf16", 2, unsafe_skip_gate=True)
    assert unsafe["name"] == "openvino-bf16" and unsafe["gate"].startswith("SKIPPED (--unsafe-skip-engine-gate)")


def test_detect_cli_refuses_a_failed_engine_and_states_the_choice(tiny_export, tiny_models, tmp_path, monkeypatch,
                                                                  broken_bf16, capsys):
    """`clon detect` without engine flags runs the gated choice and says so; an explicit engine that failed is
    a one-line error (exit 2); the unsafe flag runs it anyway, and the meta JSON records which."""
    import cv2

    from clon.benchmarks.latency.synthetic import write_bench_bundle
    from clon.cli import main
    from clon.export.graphs import preprocessing_metadata

    monkeypatch.setenv("CLON_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(ec, "cpu_flags", lambda cpuinfo=None: AMX)
    sam3, dino = tiny_models
    bundle = write_bench_bundle(tmp_path / "b.clon", tiny_export.graphs, tiny_export.tokenizer, 2,
                                {"sam3": sam3.info, "dinov3": dino.info}, preprocessing_metadata(sam3, dino), "fp32")
    image = tmp_path / "000000.png"
    cv2.imwrite(str(image), np.full((96, 128, 3), 120, np.uint8))
    base = ["detect", "--bundle", str(bundle), str(image), "--kept-per-prompt", "5", "--threads", "2"]
    assert main(base + ["--out", str(tmp_path / "d.json")]) == 0
    meta = json.loads((tmp_path / "d.meta.json").read_text())["engine"]
    assert meta["requested"] == "auto" and meta["name"] != "openvino-bf16" and meta["gate"] in ("passed", "reference")
    assert meta["tried"]["openvino-bf16"]["gate"] == "FAILED"
    assert f"engine {meta['name']} chosen by --engine auto" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "e.json"), "--engine", "openvino", "--compute", "bf16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("clon: error: --engine openvino --compute bf16: openvino-bf16 FAILED the engine gate")
    assert "graph " in err[-1] and "cosine" in err[-1]
    assert main(base + ["--out", str(tmp_path / "f.json"), "--engine", "openvino", "--compute", "bf16",
                        "--unsafe-skip-engine-gate"]) == 0
    meta = json.loads((tmp_path / "f.meta.json").read_text())["engine"]
    assert meta["name"] == "openvino-bf16" and meta["gate"].startswith("SKIPPED")


def test_health_states_the_engine_choice():
    from types import SimpleNamespace

    from clon.runtime.server import _health

    det = SimpleNamespace(templates=SimpleNamespace(obj_ids=[1], names=["duck"]), random_weights=True, source="sam3",
                          calibration=None, engine_choice={"name": "openvino-bf16", "gate": "passed"})
    assert _health(det)["engine"] == {"name": "openvino-bf16", "gate": "passed"}


@pytest.fixture
def decoder_broken_in_bf16(monkeypatch):
    """OpenVINO bf16 returns the SAM 3 decoder's outputs with 20 % noise; every other graph, and fp32, untouched."""
    from clon.runtime.openvino_engine import OpenVINOSession

    real = OpenVINOSession.run

    def run(self, output_names, feeds, run_options=None):
        outs = real(self, output_names, feeds, run_options)
        if self.precision != "bf16" or "presence_logits" not in [o.name for o in self.get_outputs()]:
            return outs
        rng = np.random.default_rng(0)
        return [o + 0.2 * np.ptp(o) * rng.standard_normal(o.shape).astype(o.dtype) if o.dtype.kind == "f" else o
                for o in outs]

    monkeypatch.setattr(OpenVINOSession, "run", run)
    monkeypatch.setattr("clon.runtime.openvino_engine.cpu_has_bf16", lambda: True)


def test_bf16_failing_on_one_graph_is_gated_again_with_that_graph_in_fp32(tiny_export, tiny_models, tmp_path,
                                                                          monkeypatch, decoder_broken_in_bf16):
    """bf16 broken on the decoder only: auto gates "openvino-bf16-mixed" (the decoder in fp32, the rest bf16), which
    passes; sessions made from the choice run the decoder in fp32 and the vision graph in bf16."""
    from clon.artifacts.bundle import read_bundle
    from clon.benchmarks.latency.synthetic import write_bench_bundle
    from clon.export.graphs import preprocessing_metadata
    from clon.runtime.sessions import bundle_session

    monkeypatch.setenv("CLON_CACHE", str(tmp_path / "cache"))
    sam3, dino = tiny_models
    path = write_bench_bundle(tmp_path / "b.clon", tiny_export.graphs, tiny_export.tokenizer, 2,
                              {"sam3": sam3.info, "dinov3": dino.info}, preprocessing_metadata(sam3, dino), "fp32")
    bundle = read_bundle(path)
    monkeypatch.setattr(ec, "cpu_flags", lambda cpuinfo=None: AMX)
    real = ec.candidates
    monkeypatch.setattr(ec, "candidates", lambda *a: ([c for c in real(*a)[0] if c["name"] != "openvino-fp32"],
                                                      real(*a)[1]))  # not needed here: a shorter gate
    logs = []
    options, choice = ec.auto_session_options(bundle, 2, log=logs.append)
    bf16 = choice["tried"]["openvino-bf16"]
    assert not bf16["ok"] and "sam3_decoder" in bf16["failure"]
    mixed = choice["tried"][ec.MIXED]
    assert mixed["ok"] and mixed["gate"] == "passed", mixed
    record = ec.gated_results(bundle, None, 2)
    assert record["from_cache"] and record["results"][ec.MIXED]["fp32_graphs"] == ["sam3_decoder"]
    assert any("openvino-bf16-mixed (bf16, with sam3_decoder in fp32" in m for m in logs)
    forced = ec.session_options({**record["results"][ec.MIXED]}, 2)
    assert bundle_session(bundle, "sam3_decoder", forced).precision == "f32"
    assert bundle_session(bundle, "sam3_vision", forced).precision == "bf16"
    assert options == ec.session_options(choice, 2) and f"engine {choice['name']}" in logs[-1]
