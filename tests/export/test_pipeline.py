"""`clon export` end to end (tiny random models): what it holds in memory while it checks parity."""

from __future__ import annotations

import gc
import weakref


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
