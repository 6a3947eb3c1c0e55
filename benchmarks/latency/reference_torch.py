"""The PyTorch paths the runtime is measured against, on the same inputs and the same random weights.

Two torch paths, both with DINOv3 in torch on the same CNOS crops:

* **reference** (what the paper describes): transformers ``Sam3Model.forward`` once per prompt, i.e.
  the image is re-encoded (and the phrase re-tokenised and text-encoded) for every prompt, then the
  reference post-processing (score = sigmoid(logit) * sigmoid(presence) > threshold, bilinear mask
  upsampling in torch). :class:`ReferenceSam3Proposer`.
* **decomposed**: the runtime's own orchestration (``Sam3Proposer``: encode once, prompts batched in
  chunks, mask head for kept queries only) with every ONNX graph replaced by the torch module it was
  exported from (the export wrappers in ``clon.export.sam3_onnx`` / ``dinov3_onnx``).
  :class:`TorchSession` gives a torch module the three methods of ``onnxruntime.InferenceSession``
  the runtime uses, so nothing but the executor differs from the clon path.

Both use transformers' default attention (sdpa), what a PyTorch user gets; the benchmark's
``reference-eager`` path is the reference with eager attention, as a second row. Downstream stages (mask NMS, crops, scoring) are the
runtime's numpy code for every path, so they cancel out of the ratios except where the proposal
count differs.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from clon.errors import ClonError
from clon.runtime.config import SAM3_SCORE_THRESHOLD
from clon.runtime.proposals import Proposals
from clon.runtime.session_types import ModelMeta, NodeArg, SessionLike

# ----------------------------------------------------------------------------------------------------
# A torch module behind the InferenceSession interface
# ----------------------------------------------------------------------------------------------------


_ONNX_TYPES = {1: "tensor(float)", 6: "tensor(int32)", 7: "tensor(int64)", 9: "tensor(bool)", 10: "tensor(float16)"}


def onnx_signature(path: str | Path) -> tuple[list[NodeArg], list[NodeArg], dict]:
    """Inputs, outputs and ``metadata_props`` of an ONNX graph, read without its external data."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)

    def args(values):
        out = []
        for v in values:
            t = v.type.tensor_type
            dims = [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in t.shape.dim]
            out.append(NodeArg(v.name, dims, _ONNX_TYPES.get(t.elem_type, f"tensor({t.elem_type})")))
        return out

    meta = {p.key: p.value for p in model.metadata_props}
    inputs, outputs = args(model.graph.input), args(model.graph.output)
    del model
    return inputs, outputs, meta


class TorchSession(SessionLike):
    """Runs a torch module through ``run(output_names, feeds)`` like an ORT session (eval, no grad).

    ``inputs``/``outputs`` are the ONNX graph's signature, so positional module arguments are fed in
    the graph's input order and outputs are named in the graph's output order.
    """

    def __init__(self, module, inputs: list[NodeArg], outputs: list[NodeArg], metadata: dict | None = None, name: str = "torch"):
        self.module = module.eval()
        self._inputs = list(inputs)
        self._outputs = list(outputs)
        self._meta = ModelMeta(dict(metadata or {}))
        self.name = name
        self.calls = 0
        self.seconds = 0.0

    @classmethod
    def like_graph(cls, module, onnx_path: str | Path, name: str | None = None) -> "TorchSession":
        inputs, outputs, meta = onnx_signature(onnx_path)
        return cls(module, inputs, outputs, meta, name or Path(onnx_path).stem)

    def get_providers(self) -> list[str]:
        return ["torch-cpu"]

    def run(self, output_names, feeds: dict, run_options=None) -> list[np.ndarray]:
        import torch

        missing = [i.name for i in self._inputs if i.name not in feeds]
        if missing:
            raise ClonError(f"torch {self.name}: missing inputs {missing} (got {sorted(feeds)})")
        t0 = time.perf_counter()
        device = _device(self.module)
        with torch.inference_mode():
            args = [torch.from_numpy(np.ascontiguousarray(feeds[i.name])).to(device) for i in self._inputs]
            out = self.module(*args)
        if not isinstance(out, (tuple, list)):
            out = (out,)
        by_name = {o.name: t for o, t in zip(self._outputs, out)}
        names = list(output_names) if output_names else [o.name for o in self._outputs]
        try:
            result = [by_name[n].detach().cpu().numpy() for n in names]
        except KeyError as exc:
            raise ClonError(f"torch {self.name}: no output {exc.args[0]!r} (outputs {list(by_name)})") from None
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return result


def torch_sessions(sam3_model, dinov3_model, graph_paths: dict[str, Path]) -> dict[str, TorchSession]:
    """The export wrappers of ``sam3_model``/``dinov3_model`` as sessions shaped like the bundle's graphs.

    Outside an export the wrappers' attention is torch's ``scaled_dot_product_attention`` and the ViT's
    is the model's own (set to sdpa by the benchmark), so this path is PyTorch at its default best.
    """
    from clon.export.dinov3_onnx import Dinov3Graph
    from clon.export.sam3_onnx import Sam3DecoderGraph, Sam3MaskGraph, Sam3TextGraph, Sam3VisionGraph

    out: dict[str, TorchSession] = {}
    if sam3_model is not None:
        modules = {
            "sam3_vision": Sam3VisionGraph(sam3_model),
            "sam3_text": Sam3TextGraph(sam3_model),
            "sam3_decoder": Sam3DecoderGraph(sam3_model),
            "sam3_mask": Sam3MaskGraph(sam3_model),
        }
        for name, module in modules.items():
            if name in graph_paths:
                out[name] = TorchSession.like_graph(module, graph_paths[name], name)
    if dinov3_model is not None:
        out["dinov3"] = TorchSession.like_graph(Dinov3Graph(dinov3_model), graph_paths["dinov3"], "dinov3")
    return out


# ----------------------------------------------------------------------------------------------------
# The paper's reference: Sam3Model.forward once per prompt
# ----------------------------------------------------------------------------------------------------


def _device(module):
    try:
        return next(module.parameters()).device
    except StopIteration:
        return "cpu"


def _sync(device) -> None:
    if str(device).startswith("cuda"):
        import torch

        torch.cuda.synchronize()


class _StageClock:
    """Accumulates the wall time spent inside a submodule's forward (forward pre-hook + hook; CUDA synced)."""

    def __init__(self, module):
        self.seconds = 0.0
        self._t0 = None
        self._device = _device(module)
        self._handles = [module.register_forward_pre_hook(self._pre), module.register_forward_hook(self._post)]

    def _pre(self, module, args):
        _sync(self._device)
        self._t0 = time.perf_counter()

    def _post(self, module, args, output):
        _sync(self._device)
        if self._t0 is not None:
            self.seconds += time.perf_counter() - self._t0
            self._t0 = None

    def reset(self) -> None:
        self.seconds = 0.0

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def reference_postprocess(pred_logits, presence_logits, pred_masks, pred_boxes, image_hw, score_threshold: float):
    """One prompt's reference post-processing (torch tensors of batch 1) -> (masks, boxes, scores) numpy.

    score = sigmoid(logit) * sigmoid(presence) > threshold; masks: bilinear (align_corners False) to the
    image, logit > 0; boxes: normalised xyxy * (W, H, W, H).
    """
    import torch
    import torch.nn.functional as F

    h, w = image_hw
    scores = (pred_logits.sigmoid() * presence_logits.sigmoid())[0]  # [Q]
    keep = torch.nonzero(scores > score_threshold).flatten()
    if keep.numel() == 0:
        return np.zeros((0, h, w), bool), np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    logits = pred_masks[0, keep][:, None]
    masks = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)[:, 0] > 0
    boxes = pred_boxes[0, keep] * torch.tensor([w, h, w, h], dtype=pred_boxes.dtype, device=pred_boxes.device)
    return masks.cpu().numpy(), boxes.cpu().numpy().astype(np.float32), scores[keep].cpu().numpy().astype(np.float32)


class ReferenceSam3Proposer:
    """The paper's proposal stage: a full ``Sam3Model`` forward per prompt, image re-encoded each time.

    Duck-types ``Sam3Proposer.propose`` so the runtime ``Detector`` runs the rest (NMS, crops,
    descriptors, scoring) unchanged. ``preprocess`` is the runtime's SAM 3 image preprocessing
    (rgb uint8 -> pixel_values f32 [1,3,S,S]), so the model sees exactly the clon path's input.
    ``max_prompts`` (None = all) runs only the first prompts and scales the SAM 3 stage times by
    P / max_prompts: every prompt is an independent full forward, so its cost is linear in P. The
    downstream stages then see fewer proposals, which favours the reference (conservative ratio).
    """

    def __init__(self, model, tokenizer, prompt_texts: list[str], preprocess, max_prompts: int | None = None):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.prompt_texts = list(prompt_texts)
        self.preprocess = preprocess
        self.max_prompts = None if max_prompts is None else max(1, int(max_prompts))
        self.vision_clock = _StageClock(self.model.vision_encoder)
        self.text_clock = _StageClock(self.model.text_encoder)
        self.last_info: dict = {}

    def close(self) -> None:
        self.vision_clock.remove()
        self.text_clock.remove()

    def _tokens(self, text: str):
        import torch

        enc = self.tokenizer.encode(text)
        dev = _device(self.model)
        return (torch.tensor([enc.ids], dtype=torch.long, device=dev), torch.tensor([enc.attention_mask], dtype=torch.long, device=dev))

    def propose(self, rgb: np.ndarray, prompt_ids, chunk_size: int = 1, score_threshold: float = SAM3_SCORE_THRESHOLD, *, checked: bool = False):
        """rgb -> (Proposals pooled over prompts, timings) — same contract as the runtime proposer
        (``checked``: accepted for that contract; the benchmark's images are built valid)."""
        import torch

        prompt_ids = np.asarray(prompt_ids, dtype=np.int64)
        run_ids = prompt_ids if self.max_prompts is None else prompt_ids[: self.max_prompts]
        scale = len(prompt_ids) / max(1, len(run_ids))
        hw = rgb.shape[:2]
        t0 = time.perf_counter()
        pixels = torch.from_numpy(np.ascontiguousarray(self.preprocess(rgb))).to(_device(self.model))
        t_pre = time.perf_counter() - t0
        self.vision_clock.reset()
        self.text_clock.reset()
        t_forward = t_upsample = 0.0
        masks, boxes, scores, pids = [], [], [], []
        for pid in run_ids:
            ids, am = self._tokens(self.prompt_texts[int(pid)])
            t1 = time.perf_counter()
            with torch.inference_mode():
                out = self.model(pixel_values=pixels, input_ids=ids, attention_mask=am)
            _sync(pixels.device)
            t2 = time.perf_counter()
            m, b, s = reference_postprocess(out.pred_logits, out.presence_logits, out.pred_masks, out.pred_boxes, hw, score_threshold)
            t_upsample += time.perf_counter() - t2
            t_forward += t2 - t1
            del out
            masks.append(m)
            boxes.append(b)
            scores.append(s)
            pids.append(np.full(len(s), int(pid), np.int32))
        enc, txt = self.vision_clock.seconds, self.text_clock.seconds
        timings = {
            "preprocess": t_pre,
            "image_encoder": enc * scale,
            "text_encoder": txt * scale,
            "prompt_decoding": max(0.0, t_forward - enc - txt) * scale,  # fusion encoder + DETR decoder + mask head
            "mask_upsampling": t_upsample * scale,
        }
        self.last_info = {"prompts": int(len(prompt_ids)), "prompts_run": int(len(run_ids)), "time_scale": float(scale),
                          "image_encodings": int(len(run_ids))}
        if masks:
            props = Proposals(np.concatenate(masks), np.concatenate(boxes), np.concatenate(scores), np.concatenate(pids))
        else:
            h, w = hw
            props = Proposals(np.zeros((0, h, w), bool), np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32))
        return props, timings
