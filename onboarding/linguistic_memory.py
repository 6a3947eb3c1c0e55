"""Linguistic memory L_c: noun phrases written by a VLM from 10 template views (paper Sec. 3.1, app. A).

This module is the memory itself: the appendix prompt, the choice of the 10 views, the parsing of the
"- " answer lines, the colour fallback and :func:`build_memory`. The VLM back-ends that answer the
prompt (``--vlm qwen: | openai: | json: | fallback``) are in :mod:`clon.onboarding.vlm`.

A VLM answer with no parseable "- " phrase falls back to the colour phrases with a warning that names
the object; the raw answer is kept for audit either way.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np

from clon.artifacts.manifest import GENERIC_PROMPTS
from clon.artifacts.object_set import (
    MAX_PHRASE_WORDS,
    MAX_PHRASES,
    N_MEMORY_VIEWS,
    LinguisticMemory,
    ObjectInfo,
    Templates,
)
from clon.onboarding.vlm import VLM_IMAGE_SIDE, JsonMemory

# The appendix prompt (Fig. "Prompt configuration"), verbatim. {metadata} is empty or " " + sentence.
PROMPT_TEMPLATE = """[Task]
Identify the 3D object in the images. Provide candidates that define the object's full physical boundary and its most specific everyday name.

[Rules]
1. List exactly 4 identity candidates.
2. **Specific Inference**: Use the most concrete everyday name. Avoid vague words like "structure", "shape", or "item".{metadata}
3. **Spatial Awareness**: If the object is behind others or partially hidden, you MUST include spatial keywords (e.g., "Rear", "Hidden", "Tucked").
4. **Boundary Definition**: Use words that help define the object's volume and parts (e.g., "Entire body", "Extended part", "Vertical frame").
5. Color can be included to help distinguish the object, but it is NOT mandatory for every candidate.
6. Each candidate must be a short phrase (Max 4 words).
7. The last candidate must be "[Dominant Color] object".
8. Provide ONLY the list starting with "- ".

[Example]
- Rear wooden bookshelf
- Entire brown storage-unit
- Vertical side-panel
- Brown object

[Output]
-"""

# The paper's sentence for industrial sets (appendix A), used for the tags below.
INDUSTRIAL_SENTENCE = "Note that this object is an industry-relevant object. Use this to infer a professional name."
INDUSTRIAL_TAGS = {"industrial", "industrial object", "industry", "industrial part", "industry-relevant object"}
FALLBACK_SOURCE = "colour-fallback"


# ------------------------------------------------------------------------------------------------
# prompt, views, parsing


def metadata_sentence(metadata: str | None) -> str:
    """The Rule-2 metadata sentence: the paper's wording for industrial tags, a generic one otherwise."""
    if not metadata or not metadata.strip():
        return ""
    tag = metadata.strip()
    if tag.lower() in INDUSTRIAL_TAGS:
        return INDUSTRIAL_SENTENCE
    article = "an" if tag[0].lower() in "aeiou" else "a"
    return f"Note that this object is {article} {tag}. Use this to infer a more specific name."


def build_prompt(metadata: str | None = None) -> str:
    """The appendix prompt; with metadata, its sentence is appended to Rule 2 (paper appendix A)."""
    sentence = metadata_sentence(metadata)
    return PROMPT_TEMPLATE.format(metadata=f" {sentence}" if sentence else "")


def view_directions(templates: Templates) -> np.ndarray:
    """Unit directions model-centre -> camera for each view, in the model frame: -R^T t normalised."""
    c = -np.einsum("vji,vj->vi", templates.R, templates.t_mm)
    return c / np.linalg.norm(c, axis=1, keepdims=True)


def select_memory_views(directions: np.ndarray, n: int = N_MEMORY_VIEWS) -> list[int]:
    """N'_T views at regular angular intervals: farthest-point sampling on the view sphere.

    Deterministic: starts from view 0, then repeatedly adds the view whose smallest angle to the
    chosen ones is largest (ties -> lowest index). On the 42 icosphere directions this spreads the
    10 views evenly over the whole sphere.
    """
    d = np.asarray(directions, dtype=np.float64)
    n = min(n, len(d))
    chosen = [0]
    ang = np.arccos(np.clip(d @ d[0], -1.0, 1.0))
    while len(chosen) < n:
        ang_masked = ang.copy()
        ang_masked[chosen] = -1.0
        nxt = int(np.argmax(ang_masked))
        chosen.append(nxt)
        ang = np.minimum(ang, np.arccos(np.clip(d @ d[nxt], -1.0, 1.0)))
    return chosen


def _clean_phrase(text: str) -> str:
    p = text.strip().strip("*_`").strip().rstrip(".,;:").strip()
    if len(p) >= 2 and p[0] == p[-1] and p[0] in "\"'":
        p = p[1:-1].strip()
    return p.rstrip(".,;:").strip()


def parse_phrases(answer: str, max_phrases: int = MAX_PHRASES, max_words: int = MAX_PHRASE_WORDS) -> list[str]:
    """Phrases from the lines that start with "- " (the prompt's output format), in order.

    Rules (no human filtering): the first line also counts when the answer continues the prompt's
    trailing "-" (i.e. starts with a space); empty and duplicate (case-insensitive) phrases are
    dropped; phrases longer than ``max_words`` words break Rule 6 and are dropped, not truncated;
    at most ``max_phrases`` are kept.
    """
    if not answer:
        return []
    lines = answer.splitlines()
    out: list[str] = []
    seen: set[str] = set()
    for i, line in enumerate(lines):
        s = line.strip()
        if s.startswith("- "):
            text = s[2:]
        elif i == 0 and line.startswith(" ") and s and not s.startswith("-"):
            text = s  # "[Output]\n-" was continued on the same line
        else:
            continue
        p = _clean_phrase(text)
        if not p or len(p.split()) > max_words or p.lower() in seen:
            continue
        seen.add(p.lower())
        out.append(p)
        if len(out) == max_phrases:
            break
    return out


def crop_view(rgb: np.ndarray, mask: np.ndarray, side: int = VLM_IMAGE_SIDE, margin: float = 0.1) -> np.ndarray:
    """Crop a template to its object (+margin), pad to a black square, resize to ``side``."""
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        crop = rgb
    else:
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        m = int(round(margin * max(y1 - y0, x1 - x0)))
        y0, x0 = max(0, y0 - m), max(0, x0 - m)
        y1, x1 = min(rgb.shape[0], y1 + m), min(rgb.shape[1], x1 + m)
        crop = rgb[y0:y1, x0:x1]
    h, w = crop.shape[:2]
    s = max(h, w)
    sq = np.zeros((s, s, 3), np.uint8)
    sq[(s - h) // 2:(s - h) // 2 + h, (s - w) // 2:(s - w) // 2 + w] = crop
    return cv2.resize(sq, (side, side), interpolation=cv2.INTER_AREA)


# ------------------------------------------------------------------------------------------------
# colour fallback

# (name, hue range [lo, hi) in OpenCV degrees 0..180)
_HUES = (("Red", 0, 8), ("Orange", 8, 20), ("Yellow", 20, 35), ("Green", 35, 85), ("Cyan", 85, 100),
         ("Blue", 100, 130), ("Purple", 130, 150), ("Pink", 150, 170), ("Red", 170, 180))


def colour_names(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A colour name per masked pixel (black/white/gray by value/saturation, else by hue; brown = dark orange)."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)[np.asarray(mask, bool)]
    h, s, v = hsv[:, 0].astype(int), hsv[:, 1].astype(int), hsv[:, 2].astype(int)
    names = np.empty(len(h), dtype=object)
    for name, lo, hi in _HUES:
        names[(h >= lo) & (h < hi)] = name
    names[(h >= 5) & (h < 22) & (v < 150)] = "Brown"
    names[s < 50] = np.where(v[s < 50] > 170, "White", "Gray")
    names[v < 45] = "Black"
    return names


def dominant_colours(templates: Templates, view_ids: list[int], min_share: float = 0.25) -> list[tuple[str, float]]:
    """Colour names covering at least ``min_share`` of the object pixels of the views (largest first)."""
    names = np.concatenate([colour_names(templates.rgb[v], templates.mask[v]) for v in view_ids])
    if names.size == 0:
        return [("Gray", 1.0)]
    uniq, counts = np.unique(names.astype(str), return_counts=True)
    order = np.argsort(-counts, kind="stable")
    shares = [(str(uniq[i]), counts[i] / names.size) for i in order]
    keep = [(n, float(s)) for n, s in shares if s >= min_share]
    return keep or [(shares[0][0], float(shares[0][1]))]


def colour_fallback_phrases(templates: Templates, view_ids: list[int]) -> list[str]:
    return [f"{name} object" for name, _ in dominant_colours(templates, view_ids)[:2]]


# ------------------------------------------------------------------------------------------------
# building L_c


def build_memory(templates: Templates, info: ObjectInfo, index: int, backend=None, metadata: str | None = None,
                 n_views: int = N_MEMORY_VIEWS, image_side: int = VLM_IMAGE_SIDE) -> LinguisticMemory:
    """L_c for one object with the chosen backend (None = colour fallback)."""
    view_ids = select_memory_views(view_directions(templates), n_views)
    if backend is None:
        return LinguisticMemory(phrases=colour_fallback_phrases(templates, view_ids), source=FALLBACK_SOURCE,
                                view_ids=view_ids)
    if isinstance(backend, JsonMemory):
        return LinguisticMemory(phrases=backend.phrases_for(info, index), source=backend.source, view_ids=[])
    prompt = build_prompt(metadata)
    side = getattr(backend, "image_side", None) or image_side
    images = [crop_view(templates.rgb[v], templates.mask[v], side) for v in view_ids]
    raw = backend.ask(images, prompt)
    phrases = parse_phrases(raw)
    if phrases:
        return LinguisticMemory(phrases=phrases, source=backend.source, prompt=prompt, raw_answer=raw, view_ids=view_ids)
    warning = (f"object {info.obj_id} ({info.name}): {backend.source} gave no parseable '- ' phrase "
               f"(answer: {raw[:80]!r}); using the generic prompts + colour fallback")
    warnings.warn(warning, stacklevel=2)
    return LinguisticMemory(phrases=colour_fallback_phrases(templates, view_ids),
                            source=f"{FALLBACK_SOURCE} (after {backend.source})", prompt=prompt, raw_answer=raw,
                            view_ids=view_ids, warning=warning)


def generic_prompts_for(backend) -> tuple[str, ...]:
    """T_gen: the paper's ("object", "small object") unless a JSON memory gives its own "-1" list."""
    if isinstance(backend, JsonMemory) and backend.generic():
        return backend.generic()
    return GENERIC_PROMPTS
