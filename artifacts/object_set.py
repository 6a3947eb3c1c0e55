"""The onboarded object set: what ``clon onboard`` writes and ``clon export`` reads (torch-free).

Units: millimetres for every length (BOP convention: model points, poses, depth), OpenCV camera
convention (x right, y down, z forward), ``R, t`` map model coordinates to camera coordinates
(``x_cam = R @ x_model + t``).

On-disk layout (``manifest.json`` is written last, so a folder without it is not a finished set)::

    OBJECT_SET/
      manifest.json                 schema, clon version, metadata tag, generic prompts, objects, e_app, g_dis
      obj_000001/
        templates.safetensors       rgb u8 [V,H,W,3], depth_mm f32 [V,H,W], mask u8 [V,H,W],
                                    R f64 [V,3,3], t_mm f64 [V,3], K f64 [3,3]
        model_points.safetensors    points_mm f32 [N,3] (surface samples, model frame)
        memory.json                 LinguisticMemory (phrases + provenance + raw VLM answer)
        object.json                 ObjectInfo + e_app of this object; written last = object complete
        views/                      PNG previews for people (not read back)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

OBJECT_SET_SCHEMA = 1
N_TEMPLATES = 42
N_MEMORY_VIEWS = 10
MAX_PHRASES = 4
MAX_PHRASE_WORDS = 4
GENERIC_PROMPTS = ("object", "small object")
GENERIC_OBJECT_ID = -1


@dataclass
class ObjectInfo:
    """One object of the set, in BOP terms (``models_info.json``)."""

    obj_id: int
    name: str
    diameter_mm: float
    bbox_min_mm: np.ndarray  # [3] model-frame box corner (min_x, min_y, min_z)
    bbox_size_mm: np.ndarray  # [3] (size_x, size_y, size_z)


@dataclass
class Templates:
    """The N_T rendered RGB-D views of one object, with the pose and intrinsics of each view."""

    rgb: np.ndarray  # uint8 [V,H,W,3]
    depth_mm: np.ndarray  # float32 [V,H,W], 0 where no object
    mask: np.ndarray  # bool [V,H,W]
    R: np.ndarray  # float64 [V,3,3] model -> camera
    t_mm: np.ndarray  # float64 [V,3]
    K: np.ndarray  # float64 [3,3]

    @property
    def n_views(self) -> int:
        return int(self.rgb.shape[0])


@dataclass
class LinguisticMemory:
    """L_c: the noun phrases that steer SAM 3 for one object, with where they came from."""

    phrases: list[str]
    source: str  # e.g. "qwen2.5-vl:<id>", "openai:<url>#<model>", "json:<file>", "colour-fallback"
    prompt: str = ""  # the exact text sent to the VLM ("" for json / fallback)
    raw_answer: str | None = None  # the VLM's answer verbatim, for audit
    view_ids: list[int] = field(default_factory=list)  # template views shown to the VLM
    warning: str | None = None  # e.g. why the colour fallback was used


@dataclass
class OnboardedObject:
    info: ObjectInfo
    templates: Templates
    memory: LinguisticMemory
    model_points_mm: np.ndarray  # float32 [N,3]
    e_app: float  # mean normalised HS entropy over this object's views


@dataclass
class ObjectSetMemory:
    """M_C before export: everything onboarding derives from the CAD models alone.

    ``s_dis`` needs DINOv3 class tokens and is computed by the exporter, which then fixes
    (w_sem, w_app, w_geo) with ``clon.runtime.cues.cue_weights``.
    """

    objects: list[OnboardedObject]
    e_app: float  # set-level texture score (mean over all objects and views)
    g_dis: float  # geometric discriminability from centre-aligned 3D boxes
    metadata: str | None = None  # set-level tag, e.g. "industrial object"
    generic_prompts: tuple[str, ...] = GENERIC_PROMPTS
    clon_version: str = ""
    schema: int = OBJECT_SET_SCHEMA
