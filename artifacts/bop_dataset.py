"""BOP dataset reader and GT writer, torch-free: the ``load_*`` / ``save_*`` half of bop_toolkit's
``bop_toolkit_lib/inout.py`` (scene camera, GT, GT info, targets, models info, images).

Detection results files and COCO RLE live in :mod:`clon.artifacts.bop_results`.

Conventions (BOP toolkit, ``docs/bop_datasets_format.md``): lengths in millimetres; ``depth * depth_scale``
is depth in mm; ``cam_R_m2c`` / ``cam_t_m2c`` map model to camera coordinates (OpenCV); boxes are
``[x, y, w, h]`` in pixels; ``scene_*.json`` are keyed by the image id written as a string.

Dataset layout (``SPLIT`` is e.g. ``test`` or ``test_primesense``)::

    DATASET/
      camera.json  models/models_info.json  models/obj_XXXXXX.ply
      test_targets_bop19.json  test_targets_bop24.json
      SPLIT/XXXXXX/                         one folder per scene
        rgb|gray/IIIIII.png|jpg|tif         image (ITODD ships gray only)
        depth/IIIIII.png|tif                uint16, depth * depth_scale = mm
        mask/IIIIII_GGGGGG.png              full silhouette of GT instance GGGGGG (0/255)
        mask_visib/IIIIII_GGGGGG.png        visible part of it
        scene_camera.json scene_gt.json scene_gt_info.json
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clon import decode_check
from clon.decode_check import IMAGE_EXTS
from clon.errors import ClonError

IGNORE_VISIB_FRACT = 0.1  # BOP: GT with a visible fraction below this is ignored in AP
# instances of one object in one image a targets file may ask for: far above what a bin-picking image
# holds, so only a corrupt or hostile file reaches it
MAX_INST_COUNT = 1000
IMAGE_DIRS = ("rgb", "gray")
DEPTH_EXTS = (".png", ".tif")


class BopFormatError(ClonError):
    """A BOP dataset file is missing or malformed (message names the file and field)."""


# ----------------------------------------------------------------------------------------------------
# Records
# ----------------------------------------------------------------------------------------------------


@dataclass
class CameraInfo:
    """One image's entry of ``scene_camera.json``."""

    K: np.ndarray  # float64 [3,3]
    depth_scale: float  # depth_png * depth_scale = mm
    R_w2c: np.ndarray | None = None  # float64 [3,3], optional in BOP
    t_w2c_mm: np.ndarray | None = None  # float64 [3]


@dataclass
class GtInstance:
    """One GT object instance of an image (``scene_gt.json`` + ``scene_gt_info.json`` entry)."""

    obj_id: int
    R: np.ndarray  # float64 [3,3] model -> camera
    t_mm: np.ndarray  # float64 [3]
    bbox_obj: list[int] | None = None  # amodal box of the full silhouette (incl. truncated part)
    bbox_visib: list[int] | None = None  # modal box of the visible part
    px_count_all: int | None = None
    px_count_valid: int | None = None
    px_count_visib: int | None = None
    visib_fract: float | None = None


@dataclass(frozen=True)
class Target:
    """One entry of a targets file; bop24 targets name only the image (obj_id/inst_count None)."""

    scene_id: int
    im_id: int
    obj_id: int | None = None
    inst_count: int | None = None


# ----------------------------------------------------------------------------------------------------
# Small helpers
# ----------------------------------------------------------------------------------------------------


def load_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: file not found")
    try:
        with open(path, "rb") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise BopFormatError(f"{path}: not valid JSON ({exc})") from None


def _int_key(path: Path, key: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise BopFormatError(f"{path}: key {key!r}: expected an integer image id") from None


def _field(path: Path, where: str, d: Any, name: str) -> Any:
    if not isinstance(d, dict):
        raise BopFormatError(f"{path}: {where}: expected an object, got {type(d).__name__}")
    if name not in d:
        raise BopFormatError(f"{path}: {where}: missing field '{name}'")
    return d[name]


def _floats(path: Path, where: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BopFormatError(f"{path}: {where}: expected {n} numbers, got {value!r:.80}") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise BopFormatError(f"{path}: {where}: expected {n} finite numbers, got {arr.size} ({value!r:.80})")
    return arr


def _box(path: Path, where: str, value: Any) -> list[int]:
    return [int(round(v)) for v in _floats(path, where, value, 4)]


def _is_number(v: Any) -> bool:
    """A JSON number (not a bool, not a string holding digits), finite."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# ----------------------------------------------------------------------------------------------------
# Parsing of the per-scene files (pure: dict in, records out)
# ----------------------------------------------------------------------------------------------------


def parse_scene_camera(raw: Any, path: Path) -> dict[int, CameraInfo]:
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected an object keyed by image id, got {type(raw).__name__}")
    out = {}
    for key, e in raw.items():
        im_id = _int_key(path, key)
        where = f"image {im_id}"
        K = _floats(path, f"{where}: cam_K", _field(path, where, e, "cam_K"), 9).reshape(3, 3)
        depth_scale = e.get("depth_scale", 1.0)
        if not _is_number(depth_scale) or not depth_scale > 0:
            raise BopFormatError(f"{path}: {where}: depth_scale: expected a positive finite number, got {depth_scale!r:.40}")
        depth_scale = float(depth_scale)
        R = t = None
        if "cam_R_w2c" in e and "cam_t_w2c" in e:
            R = _floats(path, f"{where}: cam_R_w2c", e["cam_R_w2c"], 9).reshape(3, 3)
            t = _floats(path, f"{where}: cam_t_w2c", e["cam_t_w2c"], 3)
        out[im_id] = CameraInfo(K=K, depth_scale=depth_scale, R_w2c=R, t_w2c_mm=t)
    return out


def parse_scene_gt(raw: Any, path: Path, raw_info: Any = None, info_path: Path | None = None) -> dict[int, list[GtInstance]]:
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected an object keyed by image id, got {type(raw).__name__}")
    if raw_info is not None and not isinstance(raw_info, dict):
        raise BopFormatError(f"{info_path}: expected an object keyed by image id, got {type(raw_info).__name__}")
    out: dict[int, list[GtInstance]] = {}
    for key, insts in raw.items():
        im_id = _int_key(path, key)
        if not isinstance(insts, list):
            raise BopFormatError(f"{path}: image {im_id}: expected a list of instances, got {type(insts).__name__}")
        infos = None
        if raw_info is not None:
            infos = raw_info.get(key, raw_info.get(str(im_id)))
            if not isinstance(infos, list) or len(infos) != len(insts):
                got = "nothing" if infos is None else f"{len(infos) if isinstance(infos, list) else type(infos).__name__}"
                raise BopFormatError(
                    f"{info_path}: image {im_id}: expected {len(insts)} entries (one per GT in {path.name}), got {got}"
                )
        recs = []
        for gi, g in enumerate(insts):
            where = f"image {im_id} gt {gi}"
            obj_id = _field(path, where, g, "obj_id")
            if isinstance(obj_id, bool) or not isinstance(obj_id, int):
                raise BopFormatError(f"{path}: {where}: obj_id: expected an integer, got {obj_id!r}")
            R = _floats(path, f"{where}: cam_R_m2c", _field(path, where, g, "cam_R_m2c"), 9).reshape(3, 3)
            t = _floats(path, f"{where}: cam_t_m2c", _field(path, where, g, "cam_t_m2c"), 3)
            rec = GtInstance(obj_id=obj_id, R=R, t_mm=t)
            if infos is not None:
                inf = infos[gi]
                iw = f"image {im_id} gt {gi}"
                rec.bbox_obj = _box(info_path, f"{iw}: bbox_obj", _field(info_path, iw, inf, "bbox_obj"))
                rec.bbox_visib = _box(info_path, f"{iw}: bbox_visib", _field(info_path, iw, inf, "bbox_visib"))
                vf = _field(info_path, iw, inf, "visib_fract")
                if not isinstance(vf, (int, float)) or isinstance(vf, bool) or not (-1e-6 <= vf <= 1 + 1e-6):
                    raise BopFormatError(f"{info_path}: {iw}: visib_fract: expected a number in [0, 1], got {vf!r}")
                rec.visib_fract = float(vf)
                for name in ("px_count_all", "px_count_valid", "px_count_visib"):
                    if name in inf:
                        v = inf[name]
                        if not _is_number(v) or v < 0 or v != int(v):
                            raise BopFormatError(f"{info_path}: {iw}: {name}: expected a non-negative integer, got {v!r:.40}")
                        setattr(rec, name, int(v))
            recs.append(rec)
        out[im_id] = recs
    return out


def parse_targets(raw: Any, path: Path) -> list[Target]:
    if not isinstance(raw, list):
        raise BopFormatError(f"{path}: expected a list of targets, got {type(raw).__name__}")
    out = []
    for i, t in enumerate(raw):
        where = f"entry {i}"
        vals = {}
        for name in ("scene_id", "im_id"):
            v = _field(path, where, t, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise BopFormatError(f"{path}: {where}: {name}: expected an integer, got {v!r}")
            vals[name] = v
        obj_id = t.get("obj_id")
        if obj_id is not None and not _is_int(obj_id):
            raise BopFormatError(f"{path}: {where}: obj_id: expected an integer, got {obj_id!r:.40}")
        inst_count = t.get("inst_count")
        if inst_count is not None and not (_is_int(inst_count) and 1 <= inst_count <= MAX_INST_COUNT):
            raise BopFormatError(f"{path}: {where}: inst_count: expected an integer from 1 to {MAX_INST_COUNT}, "
                                 f"got {inst_count!r:.40}")
        out.append(Target(vals["scene_id"], vals["im_id"], obj_id, inst_count))
    return out


def parse_models_info(raw: Any, path: Path) -> dict[int, dict]:
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected an object keyed by object id, got {type(raw).__name__}")
    out = {}
    for key, e in raw.items():
        obj_id = _int_key(path, key)
        _field(path, f"object {obj_id}", e, "diameter")
        out[obj_id] = dict(e)
    return out


# ----------------------------------------------------------------------------------------------------
# Dataset reader
# ----------------------------------------------------------------------------------------------------


class BopDataset:
    """Read access to one split of a BOP dataset (any of the core sets, or one ``clon synth`` wrote).

    Per-scene JSON files are parsed once and cached; image files are read on demand.
    """

    def __init__(self, root: str | os.PathLike, split: str = "test"):
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise BopFormatError(f"{self.split_dir}: split folder not found (dataset root {self.root}, split '{split}')")
        self.name = self.root.name
        self._cam: dict[int, dict[int, CameraInfo]] = {}
        self._gt: dict[int, dict[int, list[GtInstance]]] = {}
        self._hw: dict[tuple[int, int], tuple[int, int]] = {}

    # -- dataset-level files -------------------------------------------------------------------------
    def models_info(self) -> dict[int, dict]:
        path = self.root / "models" / "models_info.json"
        return parse_models_info(load_json(path), path)

    def camera(self) -> dict:
        """``camera.json`` (fx, fy, cx, cy, width, height, depth_scale)."""
        path = self.root / "camera.json"
        raw = load_json(path)
        for name in ("width", "height"):
            _field(path, "camera", raw, name)
        return raw

    def scene_ids(self) -> list[int]:
        ids = []
        for p in self.split_dir.iterdir():
            if p.is_dir() and p.name.isdigit():
                ids.append(int(p.name))
        return sorted(ids)

    def targets_path(self, version: str = "bop19") -> Path:
        if version not in ("bop19", "bop24"):
            raise BopFormatError(f"targets version: expected 'bop19' or 'bop24', got {version!r}")
        return self.root / f"{self.split.split('_')[0]}_targets_{version}.json"

    def targets(self, version: str = "bop19") -> list[Target]:
        path = self.targets_path(version)
        return parse_targets(load_json(path), path)

    def target_images(self, version: str = "bop19") -> list[tuple[int, int]]:
        """The (scene_id, im_id) pairs a targets file selects, sorted, each once."""
        return sorted({(t.scene_id, t.im_id) for t in self.targets(version)})

    # -- per-scene files -----------------------------------------------------------------------------
    def scene_dir(self, scene_id: int) -> Path:
        d = self.split_dir / f"{scene_id:06d}"
        if not d.is_dir():
            raise BopFormatError(f"{d}: scene folder not found")
        return d

    def scene_camera(self, scene_id: int) -> dict[int, CameraInfo]:
        if scene_id not in self._cam:
            path = self.scene_dir(scene_id) / "scene_camera.json"
            self._cam[scene_id] = parse_scene_camera(load_json(path), path)
        return self._cam[scene_id]

    def scene_gt(self, scene_id: int, with_info: bool = True) -> dict[int, list[GtInstance]]:
        """GT instances per image; with ``with_info`` (default) ``scene_gt_info.json`` is required too."""
        key = scene_id if with_info else -1 - scene_id
        if key not in self._gt:
            d = self.scene_dir(scene_id)
            path = d / "scene_gt.json"
            raw_info = info_path = None
            if with_info:
                info_path = d / "scene_gt_info.json"
                raw_info = load_json(info_path)
            self._gt[key] = parse_scene_gt(load_json(path), path, raw_info, info_path)
        return self._gt[key]

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self.scene_camera(scene_id))

    def cam(self, scene_id: int, im_id: int) -> CameraInfo:
        cams = self.scene_camera(scene_id)
        if im_id not in cams:
            raise BopFormatError(f"{self.scene_dir(scene_id) / 'scene_camera.json'}: no entry for image {im_id}")
        return cams[im_id]

    def gt(self, scene_id: int, im_id: int, with_info: bool = True) -> list[GtInstance]:
        gts = self.scene_gt(scene_id, with_info)
        if im_id not in gts:
            raise BopFormatError(f"{self.scene_dir(scene_id) / 'scene_gt.json'}: no entry for image {im_id}")
        return gts[im_id]

    # -- image files ---------------------------------------------------------------------------------
    def rgb_path(self, scene_id: int, im_id: int) -> Path:
        d = self.scene_dir(scene_id)
        for sub in IMAGE_DIRS:
            for ext in IMAGE_EXTS:
                p = d / sub / f"{im_id:06d}{ext}"
                if p.is_file():
                    return p
        raise BopFormatError(f"{d}: no image for image {im_id} (looked for rgb|gray/{im_id:06d}.{'|'.join(e[1:] for e in IMAGE_EXTS)})")

    def depth_path(self, scene_id: int, im_id: int) -> Path:
        d = self.scene_dir(scene_id)
        for ext in DEPTH_EXTS:
            p = d / "depth" / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
        raise BopFormatError(f"{d / 'depth'}: no depth image {im_id:06d}.png|tif")

    def mask_path(self, scene_id: int, im_id: int, gt_idx: int, visib: bool = True) -> Path:
        sub = "mask_visib" if visib else "mask"
        return self.scene_dir(scene_id) / sub / f"{im_id:06d}_{gt_idx:06d}.png"

    def image_hw(self, scene_id: int, im_id: int) -> tuple[int, int]:
        """(height, width) of the image, from its file's header (nothing decoded): what its depth map and
        masks must match."""
        key = (scene_id, im_id)
        if key not in self._hw:
            self._hw[key] = decode_check.image_file_size(self.rgb_path(scene_id, im_id), BopFormatError)
        return self._hw[key]

    def load_rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """uint8 [H,W,3] RGB (gray images are replicated to 3 channels)."""
        import cv2

        p = self.rgb_path(scene_id, im_id)
        im = decode_check.read_image_file(p, cv2.IMREAD_UNCHANGED, BopFormatError)
        self._hw[(scene_id, im_id)] = im.shape[:2]
        if im.dtype != np.uint8:  # e.g. 16-bit gray tif
            im = np.clip(im.astype(np.float32) / max(1.0, float(np.iinfo(im.dtype).max) / 255.0), 0, 255).astype(np.uint8)
        if im.ndim == 2:
            return np.repeat(im[:, :, None], 3, axis=2)
        return np.ascontiguousarray(im[:, :, 2::-1])

    def load_depth_mm(self, scene_id: int, im_id: int) -> np.ndarray:
        """float32 [H,W] depth in mm (raw * depth_scale); 0 = no measurement. Size and channels are checked
        from the file's header against the image before it is decoded."""
        import cv2

        p = self.depth_path(scene_id, im_id)
        raw = decode_check.read_image_file(p, cv2.IMREAD_UNCHANGED, BopFormatError, channels=(1, 1), max_bits=32,
                                           hw=self.image_hw(scene_id, im_id), what="depth")
        if raw.ndim != 2 or raw.dtype == np.uint8:
            raise BopFormatError(f"{p}: depth image decodes to {raw.dtype} {list(raw.shape)}; expected a single-channel "
                                 "uint16 map (BOP: depth * depth_scale = mm)")
        return raw.astype(np.float32) * np.float32(self.cam(scene_id, im_id).depth_scale)

    def load_mask(self, scene_id: int, im_id: int, gt_idx: int, visib: bool = True) -> np.ndarray:
        """bool [H,W] GT mask (file pixels > 127), of the image's size."""
        return read_mask(self.mask_path(scene_id, im_id, gt_idx, visib), self.image_hw(scene_id, im_id))


def read_mask(path: Path, hw: tuple[int, int]) -> np.ndarray:
    """A BOP mask PNG (0/255) of an image of size ``hw`` as bool [H,W]; its size is checked from the
    header before it is decoded."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: mask file not found")
    m = decode_check.read_image_file(path, cv2.IMREAD_GRAYSCALE, BopFormatError, hw=hw, what="mask")
    if m.shape != tuple(hw):
        raise BopFormatError(f"{path}: mask decodes to {m.shape[1]}x{m.shape[0]} px but the image is {hw[1]}x{hw[0]} px")
    return m > 127


# ----------------------------------------------------------------------------------------------------
# Writers for the GT files (used by `clon synth`)
# ----------------------------------------------------------------------------------------------------


def dump_scene_camera(cams: dict[int, CameraInfo]) -> dict:
    out = {}
    for im_id in sorted(cams):
        c = cams[im_id]
        e = {"cam_K": [float(v) for v in np.asarray(c.K).reshape(-1)], "depth_scale": float(c.depth_scale)}
        if c.R_w2c is not None and c.t_w2c_mm is not None:
            e["cam_R_w2c"] = [float(v) for v in np.asarray(c.R_w2c).reshape(-1)]
            e["cam_t_w2c"] = [float(v) for v in np.asarray(c.t_w2c_mm).reshape(-1)]
        out[str(im_id)] = e
    return out


def dump_scene_gt(gts: dict[int, list[GtInstance]]) -> tuple[dict, dict]:
    """(scene_gt, scene_gt_info) JSON objects."""
    gt, info = {}, {}
    for im_id in sorted(gts):
        gt[str(im_id)] = [
            {
                "cam_R_m2c": [float(v) for v in np.asarray(g.R).reshape(-1)],
                "cam_t_m2c": [float(v) for v in np.asarray(g.t_mm).reshape(-1)],
                "obj_id": int(g.obj_id),
            }
            for g in gts[im_id]
        ]
        info[str(im_id)] = [
            {
                "bbox_obj": [int(v) for v in g.bbox_obj],
                "bbox_visib": [int(v) for v in g.bbox_visib],
                "px_count_all": int(g.px_count_all),
                "px_count_valid": int(g.px_count_valid),
                "px_count_visib": int(g.px_count_visib),
                "visib_fract": float(g.visib_fract),
            }
            for g in gts[im_id]
        ]
    return gt, info
