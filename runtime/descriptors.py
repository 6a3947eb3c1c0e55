"""Descriptors of proposals and templates through the bundle's ``dinov3`` ORT graph slot.

Any backbone the manifest's ``descriptor`` block describes (DINOv3 ViT of any size, MobileNetV2, ...):
pixel_values [B,3,S,S] -> cls_token [B,D], patch_tokens [B,(S/patch)^2,D]. The crop size, mean/std and
patch grid come from the manifest (or the graph's metadata), never from DINOv3 constants.

The CNOS crop preprocessing (mask out, crop, antialiased resize, pad, ImageNet normalise; patch
validity) lives in ``clon.runtime.preprocess`` with the SAM 3 image preprocessing.
"""

from __future__ import annotations

import time

import numpy as np

from clon.artifacts.manifest import DescriptorPreprocessing
from clon.errors import ClonError
from clon.runtime.preprocess import cnos_crop, descriptor_prep_from_graph, prepare_crops

DEFAULT_BATCH = 16  # crops per ORT call: bounds memory for ViT-L (~1 GB activations at 16)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight xyxy boxes (x1/y1 exclusive) [N,4] float32 of bool masks; empty masks give a 1-px box at 0."""
    masks = np.asarray(masks, dtype=bool)
    out = np.zeros((len(masks), 4), dtype=np.float32)
    out[:, 2:] = 1
    for i, m in enumerate(masks):
        r = np.flatnonzero(m.any(axis=1))
        if r.size:
            c = np.flatnonzero(m.any(axis=0))
            out[i] = (c[0], r[0], c[-1] + 1, r[-1] + 1)
    return out


# ----------------------------------------------------------------------------------------------------
# The DINOv3 graph
# ----------------------------------------------------------------------------------------------------


class DescriptorExtractor:
    """CNOS crops -> class descriptor + patch descriptors through the bundle's descriptor graph.

    ``dim`` (the manifest's ``descriptor.dim``) is checked against the graph's outputs when given."""

    def __init__(self, session, prep: DescriptorPreprocessing | None = None, batch_size: int = DEFAULT_BATCH,
                 dim: int | None = None):
        self.session = session
        self.dim = dim
        self.prep = prep if prep is not None else descriptor_prep_from_graph(session)
        if self.prep.size % self.prep.patch:
            raise ClonError(f"dinov3 preprocessing: crop size {self.prep.size} is not a multiple of patch {self.prep.patch}")
        self.batch_size = max(1, int(batch_size))
        inputs = [i.name for i in session.get_inputs()]
        outputs = [o.name for o in session.get_outputs()]
        self.input_name = "pixel_values" if "pixel_values" in inputs else inputs[0]
        for need in ("cls_token", "patch_tokens"):
            if need not in outputs:
                raise ClonError(f"dinov3 graph: expected output {need!r}, graph has {outputs}")
        self.last_timings: dict[str, float] = {}

    @classmethod
    def from_bundle(cls, bundle, session_options=None, batch_size: int = DEFAULT_BATCH) -> "DescriptorExtractor":
        from clon.runtime.sessions import bundle_session

        session = bundle_session(bundle, "dinov3", session_options)
        m = bundle.manifest
        return cls(session, m.descriptor, batch_size, dim=m.descriptor_model.dim)

    def run(self, pixel_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pixel_values [N,3,S,S] -> (cls [N,D], patches [N,Np,D]) in batches of ``batch_size``."""
        cls_out, patch_out = [], []
        for s in range(0, len(pixel_values), self.batch_size):
            c, p = self.session.run(["cls_token", "patch_tokens"], {self.input_name: pixel_values[s : s + self.batch_size]})
            cls_out.append(c)
            patch_out.append(p)
        if not cls_out:
            d = self.session.get_outputs()[0].shape[-1]
            d = d if isinstance(d, int) else 0
            return np.zeros((0, d), np.float32), np.zeros((0, self.prep.grid**2, d), np.float32)
        patches = np.concatenate(patch_out)
        if patches.shape[1] != self.prep.grid**2:
            raise ClonError(f"descriptor graph: patch_tokens has {patches.shape[1]} patches, expected {self.prep.grid**2} "
                            f"for {self.prep.size}/{self.prep.patch}")
        if self.dim is not None and (patches.shape[2] != self.dim or cls_out[0].shape[-1] != self.dim):
            raise ClonError(f"descriptor graph: outputs have {cls_out[0].shape[-1]}/{patches.shape[2]} channels, "
                            f"the manifest's descriptor.dim is {self.dim}")
        return np.concatenate(cls_out).astype(np.float32), patches.astype(np.float32)

    def describe(self, rgb: np.ndarray, masks: np.ndarray, boxes_xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Proposals of one image -> (cls [N,D], patches [N,Np,D], patch_valid [N,Np]).

        ``last_timings`` gets 'crops' and 'descriptor' seconds."""
        t0 = time.perf_counter()
        pv, valid = prepare_crops(rgb, masks, boxes_xyxy, self.prep)
        t1 = time.perf_counter()
        cls_tok, patches = self.run(pv)
        self.last_timings = {"crops": t1 - t0, "descriptor": time.perf_counter() - t1}
        return cls_tok, patches, valid

    def describe_templates(self, templates) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The V rendered views of one object (``Templates``: rgb [V,H,W,3], mask [V,H,W]) -> same as
        ``describe``; each view is cropped to its mask's tight box."""
        masks = np.asarray(templates.mask, dtype=bool)
        rgbs = np.asarray(templates.rgb)
        out_pv = np.zeros((len(masks), 3, self.prep.size, self.prep.size), dtype=np.float32)
        out_valid = np.zeros((len(masks), self.prep.grid**2), dtype=bool)
        boxes = mask_boxes(masks)
        for v in range(len(masks)):
            out_pv[v], out_valid[v] = cnos_crop(rgbs[v], masks[v], boxes[v], self.prep)
        cls_tok, patches = self.run(out_pv)
        return cls_tok, patches, out_valid
