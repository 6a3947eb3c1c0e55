"""`clon export` end to end (tiny random models): what it holds in memory while it checks parity."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest


def test_each_torch_model_is_freed_before_its_graph_sessions(cube_set, tmp_path, monkeypatch):
    """Full size, the SAM 3 parity step peaked at 8.8-9.2 GB with the torch model (3.4 GB) and a graph session
    in memory at once. Every onnxruntime session that parity opens must now find the torch model gone."""
    import clon.export.descriptor_backbones as descriptors
    import clon.export.models as models
    import clon.export.parity as parity
    from clon.artifacts.bundle import read_bundle
    from clon.export.pipeline import ExportOptions, export_bundle

    alive: dict[str, weakref.ref] = {}  # module or parameter path -> weak reference
    get_sam3, get_descriptor, make = models.get_sam3, descriptors.get_descriptor, parity._session

    def track(name, model):
        """Every submodule and parameter: transformers' method caches kept a SAM 3 decoder alive, and
        onnxscript's rewrite rules the last exported graph's parameters."""
        alive.update({f"{name}.{path or 'model'}": weakref.ref(m) for path, m in model.named_modules()})
        alive.update({f"{name}.{path}": weakref.ref(t) for path, t in model.named_parameters()})

    def tracked_sam3(*args, **kwargs):
        loaded = get_sam3(*args, **kwargs)
        track("sam3", loaded.model)
        return loaded

    def tracked_descriptor(*args, **kwargs):
        loaded = get_descriptor(*args, **kwargs)
        track("dinov3", loaded.graph)
        return loaded

    opened = []

    def session(path, options=None):
        gc.collect()
        opened.append((path.name, [name for name, ref in alive.items() if ref() is not None]))
        return make(path, options)

    monkeypatch.setattr(models, "get_sam3", tracked_sam3)
    monkeypatch.setattr(descriptors, "get_descriptor", tracked_descriptor)
    monkeypatch.setattr(parity, "_session", session)
    out = export_bundle(cube_set, tmp_path / "x.clon", ExportOptions(random="tiny", attn_chunk=16))

    parity_sessions = [(name, held) for name, held in opened if name.startswith(("sam3_", "dinov3"))]
    assert {name for name, _ in parity_sessions} >= {"dinov3.onnx", "sam3_vision.onnx", "sam3_text.onnx",
                                                     "sam3_decoder.onnx", "sam3_mask.onnx"}
    for name, held in parity_sessions:
        assert not held, f"{name} opened while {held[:5]} (of {len(held)}) still held"
    assert set(read_bundle(out, cache_dir=tmp_path / "cache").raw_manifest["parity"]) == {
        "sam3_vision", "sam3_text", "sam3_decoder", "sam3_mask", "dinov3"}


def _reuse_source(tiny_models, tiny_export, object_set, out, opts):
    """A bundle of the session's tiny graphs carrying the identities ``opts`` gives them (seed 0, chunk 16:
    how ``tiny_export`` was made)."""
    from clon.export.dinov3_onnx import dinov3_preprocessing
    from clon.export.graph_identity import export_identities, graph_identities
    from clon.export.pack import pack_bundle
    from clon.export.sam3_onnx import sam3_preprocessing

    sam3, dinov3 = tiny_models
    return pack_bundle(object_set, tiny_export.graphs, out, {"sam3": sam3.info, "descriptor": dinov3.info},
                       tokenizer=tiny_export.tokenizer, parity={"sam3_text": {"text_features": 3e-7}},
                       preprocessing={"sam3": sam3_preprocessing(sam3.model), "dinov3": dinov3_preprocessing(dinov3)},
                       identities=graph_identities(export_identities(opts)))


class _Loaded(Exception):
    """A model loader was called."""


def test_reuse_takes_matching_graphs_without_loading_a_model(tiny_models, tiny_export, cube_set, tmp_path, monkeypatch, capsys):
    import zipfile

    import clon.export.descriptor_backbones as descriptors
    import clon.export.models as models
    from clon.artifacts.bundle import read_bundle
    from clon.export.pipeline import ExportOptions, export_bundle

    opts = ExportOptions(random="tiny", attn_chunk=16)
    earlier = _reuse_source(tiny_models, tiny_export, cube_set, tmp_path / "earlier.clon", opts)
    monkeypatch.setattr(models, "get_sam3", lambda *a, **k: (_ for _ in ()).throw(_Loaded("sam3")))
    monkeypatch.setattr(descriptors, "get_descriptor", lambda *a, **k: (_ for _ in ()).throw(_Loaded("descriptor")))
    out = export_bundle(cube_set, tmp_path / "again.clon", ExportOptions(random="tiny", attn_chunk=16, reuse=str(earlier)))
    assert "reused dinov3, sam3_vision, sam3_text, sam3_decoder, sam3_mask\n" in capsys.readouterr().err
    with zipfile.ZipFile(earlier) as a, zipfile.ZipFile(out) as b:
        graphs = [n for n in a.namelist() if n.startswith(("models/", "tokenizer/"))]
        assert len(graphs) >= 6 and all(a.read(n) == b.read(n) for n in graphs)
    again = read_bundle(out).manifest
    assert again.parity == {"sam3_text": {"text_features": 3e-7}}  # the recorded parity travels with its graph
    assert again.graphs["dinov3"].identity == read_bundle(earlier).manifest.graphs["dinov3"].identity
    np.testing.assert_allclose(read_bundle(out).arrays["template_cls"], read_bundle(earlier).arrays["template_cls"], atol=1e-6)

    # another attention form: SAM 3 is exported anew (its loader runs), the descriptor is still reused
    with pytest.raises(_Loaded, match="sam3"):
        export_bundle(cube_set, tmp_path / "chunked.clon",
                      ExportOptions(random="tiny", attn_chunk=16, attention="chunked", reuse=str(earlier)))
    assert "exported anew (identity differs): sam3_vision" in capsys.readouterr().err
    with pytest.raises(_Loaded, match="descriptor"):  # another seed: other weights for both
        export_bundle(cube_set, tmp_path / "seed1.clon", ExportOptions(random="tiny", attn_chunk=16, seed=1, reuse=str(earlier)))
