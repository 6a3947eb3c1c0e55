"""SAM 3 proposals: one image encoding, all prompts decoded in batched chunks, masks for kept queries."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Proposals:
    """Class-agnostic candidate regions pooled over prompts (before or after mask NMS)."""

    masks: np.ndarray  # bool [N,H,W] at image resolution
    boxes_xyxy: np.ndarray  # float32 [N,4] pixels
    scores: np.ndarray  # float32 [N] sigmoid(logit) * sigmoid(presence)
    prompt_ids: np.ndarray  # int32 [N] index into the bundle's prompt list (provenance only)

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def select(self, keep: np.ndarray) -> "Proposals":
        return Proposals(self.masks[keep], self.boxes_xyxy[keep], self.scores[keep], self.prompt_ids[keep])
