"""Session creation: freed buffers go back to the OS (``SessionOptions.release_buffers``)."""

import subprocess
import sys

import pytest

from clon.runtime.sessions import SessionOptions

# Big buffers freed between small live ones: from glibc's heap they stay resident (the dynamic mmap
# threshold rises to the size of the first freed block); with a 1 MB threshold each one is unmapped.
PROGRAM = """
import sys
import numpy as np
import onnx
from onnx import helper, TensorProto
from clon.runtime.sessions import SessionOptions, make_session

def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024

g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                      [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                      [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
make_session(model.SerializeToString(), SessionOptions(release_buffers=sys.argv[1] == "1"))
np.ones(2 << 20)  # a first 16 MB block, freed: this is what raises glibc's dynamic threshold
base = rss_mb()
big, small = [], []
for _ in range(40):
    big.append(np.ones(2 << 20))  # 16 MB each, touched
    small.append(np.ones(1000))
held = rss_mb()
del big
print(round(held - base), round(rss_mb() - base))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc and /proc are Linux-only")
def test_freed_tensors_are_returned_to_the_os():
    def run(flag):
        out = subprocess.run([sys.executable, "-c", PROGRAM, flag], capture_output=True, text=True, check=True).stdout
        return [int(v) for v in out.split()]

    held, after = run("1")
    assert held > 500 and after < 50, (held, after)  # 640 MB held, all of it returned
    assert SessionOptions().release_buffers


# ------------------------------------------------------------------------- graph sizes vs the bundle
SAM3_SIDE, TEXT_D, DESC_D = 64, 4, 8


def _identity_graph(path, inputs: dict, outputs: dict, source: str):
    """A graph with the contract's input/output names, each output an Identity of ``source``: only its
    declared shapes matter to the checks at session creation."""
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", [source], [name]) for name in outputs], path.stem,
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs.items()],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    onnx.save(model, str(path))
    return path


def _sam3_graphs(folder, side=SAM3_SIDE, text_d=TEXT_D):
    img = [1, 3, side, side]
    text = {"text_features": ["P", 32, text_d], "text_mask": ["P", 32]}
    vision = _identity_graph(folder / "sam3_vision.onnx", {"pixel_values": img},
                             dict.fromkeys(("fpn_0", "fpn_1", "fpn_2", "pos_2"), img), "pixel_values")
    decoder = _identity_graph(folder / "sam3_decoder.onnx", {"fpn_2": img, "pos_2": img, **text},
                              dict.fromkeys(("pred_boxes", "pred_logits", "presence_logits", "queries", "memory"),
                                            ["P", 32, text_d]), "text_features")
    mask = _identity_graph(folder / "sam3_mask.onnx", {"fpn_0": img, "fpn_1": img, "memory": ["P", 32, text_d], **text,
                                                        "queries": ["P", 32, text_d]}, {"pred_masks": img}, "fpn_0")
    return {"sam3_vision": vision, "sam3_decoder": decoder, "sam3_mask": mask}


def _bundle(tmp_path, graphs: dict, prompt_d=TEXT_D, descriptor_dim=DESC_D, crop=32):
    import numpy as np

    from clon.artifacts.bundle import read_bundle
    from clon.artifacts.manifest import ObjectEntry, PromptEntry
    from clon.export.pack import cue_record, write_packed
    from clon.export.toy_bundle import synthetic_object_arrays, toy_dinov3_graph

    graphs = {"dinov3": toy_dinov3_graph(tmp_path / "dinov3.onnx", dim=descriptor_dim, size=crop), **graphs}
    arrays = synthetic_object_arrays(2, dim=DESC_D, n_patches=4, n_views=2, n_points=5)
    arrays["prompt_features"] = np.ones((2, 32, prompt_d), np.float32)
    arrays["prompt_mask"] = np.ones((2, 32), np.int64)
    tokenizer = tmp_path / "tokenizer.json"
    tokenizer.write_text("{}")
    out = write_packed(tmp_path / "b.clon", graphs, tokenizer, arrays,
                       [ObjectEntry(1, "duck", 0), ObjectEntry(2, "mug", 1)], [PromptEntry("object"), PromptEntry("duck", 1, 0)],
                       cue_record(0.5, 0.1, 0.5), model_info={"dinov3": {"source": "toy", "random_weights": True}},
                       preprocessing={"dinov3": {"size": 32, "patch": 16}, "sam3": {"size": SAM3_SIDE}}, precision="fp32")
    return read_bundle(out, cache_dir=tmp_path / "cache")


def test_graphs_that_fit_the_bundle_open(tmp_path):
    from clon.runtime.sessions import bundle_session

    b = _bundle(tmp_path, _sam3_graphs(tmp_path))
    for g in ("dinov3", "sam3_vision", "sam3_decoder", "sam3_mask"):
        assert bundle_session(b, g).get_inputs()
    assert b._arrays is None  # the check read the safetensors header only, not the arrays


def test_a_dynamic_feature_axis_is_not_refused(tmp_path):
    from clon.runtime.sessions import bundle_session

    b = _bundle(tmp_path, _sam3_graphs(tmp_path, text_d="D"))
    assert bundle_session(b, "sam3_decoder").get_inputs()[2].shape == ["P", 32, "D"]


@pytest.mark.parametrize("case,graph,match", [
    ("descriptor D", "dinov3", r"'dinov3' output 'cls_token' axis 1 is 32, but the template descriptors' channels "
                               r"\(template_cls\) is 8"),
    ("crop side", "dinov3", r"'dinov3' input 'pixel_values' axis 2 is 64, but preprocessing.dinov3.size is 32"),
    ("sam3 size", "sam3_vision", r"'sam3_vision' input 'pixel_values' axis 2 is 48, but preprocessing.sam3.size is 64"),
    ("prompt D", "sam3_decoder", r"'sam3_decoder' input 'text_features' axis 2 is 16, but the prompt_features channels"),
    ("prompt D", "sam3_mask", r"'sam3_mask' input 'text_features' axis 2 is 16, but the prompt_features channels"),
])
def test_graph_sizes_that_differ_from_the_bundle_are_named(tmp_path, case, graph, match):
    """Template/prompt feature dimensions and image sides were never compared with the graphs: a bundle
    whose graphs and arrays came from different exports failed mid-detection inside onnxruntime."""
    from clon.artifacts.bundle import BundleError
    from clon.runtime.sessions import bundle_session

    b = _bundle(tmp_path, _sam3_graphs(tmp_path, side=48 if case == "sam3 size" else SAM3_SIDE,
                                       text_d=16 if case == "prompt D" else TEXT_D),
                descriptor_dim=32 if case == "descriptor D" else DESC_D, crop=64 if case == "crop side" else 32)
    with pytest.raises(BundleError, match=match):
        bundle_session(b, graph)
