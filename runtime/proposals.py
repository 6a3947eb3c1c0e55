"""SAM 3 proposals: one image encoding, all prompts decoded in batched chunks, masks for kept queries."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from clon.artifacts.manifest import GRAPH_SIGNATURES, SAM3_RUNTIME_GRAPHS, TEXT_LEN, Sam3Preprocessing
from clon.errors import ClonError
from clon.runtime.config import DEFAULT_CHUNK, SAM3_SCORE_THRESHOLD
from clon.runtime.inputs import check_rgb
from clon.runtime.masks import PackedMasks
from clon.runtime.preprocess import preprocess


@dataclass
class Proposals:
    """Class-agnostic candidate regions pooled over prompts (before or after mask NMS).

    ``masks`` may be given as bool [N,H,W]; it is stored bit-packed (runtime/masks.py), since before
    NMS there can be thousands. ``masks.unpack()`` gives bool masks."""

    masks: PackedMasks  # [N,H,W] at image resolution, 1 bit per pixel
    boxes_xyxy: np.ndarray  # float32 [N,4] pixels
    scores: np.ndarray  # float32 [N] sigmoid(logit) * sigmoid(presence)
    prompt_ids: np.ndarray  # int32 [N] index into the bundle's prompt list (provenance only)

    def __post_init__(self) -> None:
        self.masks = PackedMasks.pack(self.masks)

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def select(self, keep: np.ndarray) -> "Proposals":
        return Proposals(self.masks[keep], self.boxes_xyxy[keep], self.scores[keep], self.prompt_ids[keep])


# ----------------------------------------------------------------------------------------------------
# SAM 3 proposer (torch-free): sam3_vision once, sam3_decoder over prompt chunks, sam3_mask for hits
# ----------------------------------------------------------------------------------------------------

DECODER_INPUTS, DECODER_OUTPUTS = GRAPH_SIGNATURES["sam3_decoder"]
MASK_INPUTS = GRAPH_SIGNATURES["sam3_mask"][0]


class ProposerError(ClonError):
    """Bad prompt ids/features for the SAM 3 proposer, or a bundle whose SAM 3 graphs do not fit."""


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def query_scores(pred_logits: np.ndarray, presence_logits: np.ndarray) -> np.ndarray:
    """SAM 3's per-query score: sigmoid(logit) * sigmoid(presence), [P,Q]."""
    return (_sigmoid(pred_logits.astype(np.float32)) * _sigmoid(presence_logits.astype(np.float32))).astype(np.float32)


def upsample_masks(mask_logits: np.ndarray, hw: tuple[int, int]) -> PackedMasks:
    """[K,h,w] logits -> packed [K,H,W]: bilinear (half-pixel centres = align_corners False), then > 0.
    One bool mask exists at a time."""
    import cv2

    h, w = int(hw[0]), int(hw[1])
    out = PackedMasks.empty(len(mask_logits), h, w)
    for i, m in enumerate(mask_logits):
        out.set(i, cv2.resize(np.ascontiguousarray(m, dtype=np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0)
    return out


def _empty(hw) -> Proposals:
    h, w = hw
    return Proposals(PackedMasks.empty(0, h, w), np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32))


class Sam3Proposer:
    """Text-prompted SAM 3 proposals from a bundle's graphs, with no torch.

    The image is encoded once; the precomputed prompt features are decoded ``chunk_size`` prompts
    per call; the mask head runs only for prompts with a query above the threshold, one prompt per call,
    and only for those queries (the pixel decoder is ~120 GFLOPs per prompt at full size). Masks are
    bit-packed as they are upsampled (runtime/masks.py). ``last_info`` holds counts.
    """

    def __init__(self, vision, decoder, mask, prompt_features: np.ndarray, prompt_mask: np.ndarray, prep=None):

        self.vision, self.decoder, self.mask = vision, decoder, mask
        self.prep = prep or Sam3Preprocessing()
        for sess, want, name in ((decoder, DECODER_INPUTS, "sam3_decoder"), (mask, MASK_INPUTS, "sam3_mask")):
            got = tuple(i.name for i in sess.get_inputs())
            if got != want:
                raise ProposerError(f"{name} graph: expected inputs {list(want)}, got {list(got)}")
        self.prompt_features = np.zeros((0, TEXT_LEN, 256), np.float32)
        self.prompt_mask = np.zeros((0, TEXT_LEN), np.int64)
        self.add_prompts(prompt_features, prompt_mask)
        self.last_info: dict = {}

    @classmethod
    def from_bundle(cls, bundle, session_options=None) -> "Sam3Proposer":
        from clon.runtime.sessions import bundle_session

        arrays = bundle.arrays
        for need in ("prompt_features", "prompt_mask"):
            if need not in arrays:
                raise ProposerError(f"{bundle.path}: bundle arrays lack {need!r} (exported without SAM 3?)")
        sessions = [bundle_session(bundle, g, session_options) for g in SAM3_RUNTIME_GRAPHS]
        return cls(*sessions, arrays["prompt_features"], arrays["prompt_mask"], bundle.manifest.sam3)

    @property
    def num_prompts(self) -> int:
        return int(self.prompt_features.shape[0])

    def add_prompts(self, features: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Append embedded phrases (``TextEncoder.embed``); returns their prompt ids."""
        features = np.asarray(features, np.float32)
        mask = np.asarray(mask).astype(np.int64)
        if features.ndim != 3 or mask.shape != features.shape[:2]:
            raise ProposerError(f"prompt features: expected [P,L,D] with mask [P,L], got {features.shape} and {mask.shape}")
        if self.num_prompts and features.shape[1:] != self.prompt_features.shape[1:]:
            raise ProposerError(f"prompt features: expected [P,{self.prompt_features.shape[1]},{self.prompt_features.shape[2]}], got {features.shape}")
        start = self.num_prompts
        self.prompt_features = features if not start else np.concatenate([self.prompt_features, features])
        self.prompt_mask = mask if not start else np.concatenate([self.prompt_mask, mask])
        return np.arange(start, self.num_prompts, dtype=np.int64)

    def encode_image(self, pixel_values: np.ndarray) -> dict[str, np.ndarray]:
        outs = self.vision.run(None, {"pixel_values": pixel_values})
        return dict(zip((o.name for o in self.vision.get_outputs()), outs))

    def decode(self, feats: dict, prompt_ids: np.ndarray) -> dict[str, np.ndarray]:
        """One decoder call for ``prompt_ids`` -> {pred_boxes, pred_logits, presence_logits, queries, memory}."""
        outs = self.decoder.run(list(DECODER_OUTPUTS), {
            "fpn_2": feats["fpn_2"], "pos_2": feats["pos_2"],
            "text_features": self.prompt_features[prompt_ids], "text_mask": self.prompt_mask[prompt_ids]})
        return dict(zip(DECODER_OUTPUTS, outs))

    def mask_logits(self, feats: dict, dec: dict, rows: np.ndarray, prompt_ids: np.ndarray, query_idx: list[np.ndarray]) -> list[np.ndarray]:
        """Mask head for decoder rows ``rows`` (one per hit prompt) and their kept queries -> [K_i,4g,4g] each."""
        kmax = max(len(q) for q in query_idx)
        queries = np.zeros((len(rows), kmax, dec["queries"].shape[-1]), np.float32)
        for j, (r, q) in enumerate(zip(rows, query_idx)):
            queries[j, : len(q)] = dec["queries"][r, q]
        (masks,) = self.mask.run(None, {
            "fpn_0": feats["fpn_0"], "fpn_1": feats["fpn_1"], "memory": dec["memory"][rows],
            "text_features": self.prompt_features[prompt_ids], "text_mask": self.prompt_mask[prompt_ids],
            "queries": queries})
        return [masks[j, : len(q)] for j, q in enumerate(query_idx)]

    def score_matrix(self, rgb: np.ndarray, prompt_ids=None, chunk_size: int = DEFAULT_CHUNK) -> np.ndarray:
        """Every query's score [P,Q] for ``prompt_ids`` on ``rgb`` (no mask head): what threshold
        calibration (runtime/threshold_calibration.py) ranks. ``rgb`` must already have passed ``check_rgb``."""
        ids = self._check_ids(prompt_ids)
        feats = self.encode_image(preprocess(rgb, self.prep))
        step = max(1, int(chunk_size))
        rows = [query_scores(**{k: v for k, v in self.decode(feats, ids[s : s + step]).items() if k in ("pred_logits", "presence_logits")})
                for s in range(0, len(ids), step)]
        return np.concatenate(rows) if rows else np.zeros((0, 0), np.float32)

    def _check_ids(self, prompt_ids) -> np.ndarray:
        ids = np.asarray(prompt_ids if prompt_ids is not None else np.arange(self.num_prompts)).astype(np.int64).reshape(-1)
        bad = ids[(ids < 0) | (ids >= self.num_prompts)]
        if len(bad):
            raise ProposerError(f"prompt ids {bad[:5].tolist()} out of range: the proposer has {self.num_prompts} prompts")
        return ids

    def propose(self, rgb: np.ndarray, prompt_ids=None, chunk_size: int = DEFAULT_CHUNK, score_threshold: float = SAM3_SCORE_THRESHOLD, *,
                checked: bool = False):
        """rgb uint8 [H,W,3] -> (Proposals pooled over prompts, timings {stage: seconds}).

        The image goes through ``clon.runtime.inputs.check_rgb`` unless ``checked`` says the caller already
        did (the detector validates each image once)."""
        if not checked:
            rgb = check_rgb(rgb)
        ids = self._check_ids(prompt_ids)
        chunk_size = max(1, int(chunk_size))
        hw = rgb.shape[:2]
        timings = {"preprocess": 0.0, "image_encoder": 0.0, "prompt_decoding": 0.0, "mask_decoding": 0.0, "mask_upsampling": 0.0}
        t0 = time.perf_counter()
        pixels = preprocess(rgb, self.prep)
        t1 = time.perf_counter()
        feats = self.encode_image(pixels)
        timings["preprocess"], timings["image_encoder"] = t1 - t0, time.perf_counter() - t1
        scale = np.array([hw[1], hw[0], hw[1], hw[0]], np.float32)
        masks, boxes, scores, pids = [], [], [], []
        hits = kept = 0
        for s in range(0, len(ids), chunk_size):
            chunk = ids[s : s + chunk_size]
            t = time.perf_counter()
            dec = self.decode(feats, chunk)
            sc = query_scores(dec["pred_logits"], dec["presence_logits"])  # [p,Q]
            keep = sc > score_threshold
            rows = np.flatnonzero(keep.any(axis=1))
            timings["prompt_decoding"] += time.perf_counter() - t
            if not len(rows):
                continue
            for r in rows:  # one prompt per mask-head call: its peak grows ~0.5 GB per prompt, its time does not shrink
                t = time.perf_counter()
                q = np.flatnonzero(keep[r])
                (logits,) = self.mask_logits(feats, dec, np.array([r]), chunk[[r]], [q])
                timings["mask_decoding"] += time.perf_counter() - t
                t = time.perf_counter()
                masks.append(upsample_masks(logits, hw))
                boxes.append(np.clip(dec["pred_boxes"][r, q].astype(np.float32) * scale, 0, scale))
                scores.append(sc[r, q])
                pids.append(np.full(len(q), int(chunk[r]), np.int32))
                timings["mask_upsampling"] += time.perf_counter() - t
                kept += len(q)
            hits += len(rows)
        self.last_info = {"prompts": int(len(ids)), "prompts_with_hits": hits, "kept_queries": kept,
                          "image_encodings": 1, "decoder_calls": -(-len(ids) // chunk_size) if len(ids) else 0}
        if not masks:
            return _empty(hw), timings
        return Proposals(PackedMasks.concatenate(masks), np.concatenate(boxes).astype(np.float32),
                         np.concatenate(scores).astype(np.float32), np.concatenate(pids)), timings
