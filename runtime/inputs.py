"""Reading and checking what a user hands the detector: RGB image, depth map, camera intrinsics.

Every bad input becomes a named ``InputError`` (a ``ClonError``) that says which file/array, what was
expected and what was found. Documented conversions (and only these) happen silently:

* grayscale image (1 channel, e.g. ITODD) -> replicated to 3 channels;
* RGBA / BGRA image -> alpha dropped;
* 16-bit image file -> 8 bit by ``v >> 8`` (files only; arrays must already be uint8);
* depth NaN / inf / <= 0 -> 0 = "no measurement" (sensors write NaN for holes);
* depth files: uint16 PNG/TIFF times ``depth_scale`` (BOP: depth * depth_scale = mm); ``.npy``
  float arrays need their unit given (``depth_units`` 'mm' or 'm').

Units everywhere inside the runtime: depth in millimetres, K a 3 x 3 OpenCV matrix in pixels.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from clon.decode_check import IMAGE_EXTS, decode_checked, image_file_size, image_header, read_encoded, read_npy
from clon.errors import ClonError
from clon.runtime.config import MAX_IMAGE_PIXELS

MIN_IMAGE_SIDE = 16
# A depth map in millimetres of a table-top / bin scene has a median of 200 - 5000; a median below this
# is almost surely metres passed as millimetres (the detector would then be off by 1000x).
MIN_PLAUSIBLE_MEDIAN_DEPTH_MM = 20.0


class InputError(ClonError):
    """An image, depth map or camera file/array the detector cannot use as given."""


# ----------------------------------------------------------------------------------------------------
# RGB
# ----------------------------------------------------------------------------------------------------


def check_rgb(rgb, name: str = "image", max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Validate an in-memory RGB image: uint8 [H,W,3] (gray [H,W] is replicated, a 4th channel dropped)."""
    if not isinstance(rgb, np.ndarray):
        raise InputError(f"{name}: expected a numpy array uint8 [H,W,3], got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise InputError(
            f"{name}: expected dtype uint8 (0-255), got {rgb.dtype}; convert first, e.g. "
            "(img * 255).round().astype(np.uint8) for floats in [0,1] or (img >> 8).astype(np.uint8) for uint16"
        )
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, axis=2)
    elif rgb.ndim == 3 and rgb.shape[2] == 1:
        rgb = np.repeat(rgb, 3, axis=2)
    elif rgb.ndim == 3 and rgb.shape[2] == 4:
        rgb = rgb[..., :3]
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"{name}: expected [H,W,3] (or gray [H,W]), got shape {rgb.shape}")
    h, w = rgb.shape[:2]
    if min(h, w) < MIN_IMAGE_SIDE:
        raise InputError(f"{name}: image of {w}x{h} px is too small (need both sides >= {MIN_IMAGE_SIDE})")
    if h * w > max_pixels:
        raise InputError(
            f"{name}: image of {w}x{h} = {h * w / 1e6:.1f} MP exceeds the limit of {max_pixels / 1e6:.0f} MP; "
            "downscale it (the models see at most ~1 MP anyway)"
        )
    return np.ascontiguousarray(rgb)


def read_image(path: str | os.PathLike, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Read an image file as RGB uint8 [H,W,3] (conversions: see the module docstring).

    Files are as hostile as request bodies: the same header pre-check as ``decode_image_bytes``.
    """
    return decode_image_bytes(read_encoded(path, InputError, max_pixels), str(path), max_pixels)


def image_size(path: str | os.PathLike, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """(height, width) of an image file from its header alone: what its depth map must match."""
    return image_file_size(path, InputError, max_pixels)


def decode_image_bytes(data: bytes, name: str = "request image", max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Encoded PNG/JPEG/TIFF/BMP/WebP bytes -> RGB uint8 [H,W,3]; the one decode path (``read_image`` uses it).

    The declared size, channels and bit depth are checked from the header before OpenCV decodes
    anything (``clon.decode_check``); formats without a header check are refused.
    """
    import cv2

    img = decode_checked(data, name, cv2.IMREAD_UNCHANGED, InputError, max_pixels)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(f"{name}: image pixels of type {img.dtype} are not supported (expected 8- or 16-bit)")
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]  # OpenCV decodes BGR
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., [2, 1, 0]]
    return check_rgb(np.ascontiguousarray(img), name=name, max_pixels=max_pixels)


# ----------------------------------------------------------------------------------------------------
# Depth
# ----------------------------------------------------------------------------------------------------


def check_depth(depth_mm, image_hw: tuple[int, int], name: str = "depth") -> np.ndarray:
    """Validate a depth map in millimetres: float/uint16 [H,W] of the image's size -> float32 mm.

    Non-finite and negative values become 0 (no measurement). A map whose median valid value is below
    ``MIN_PLAUSIBLE_MEDIAN_DEPTH_MM`` is refused as "probably metres" instead of giving silent garbage.
    """
    if not isinstance(depth_mm, np.ndarray):
        raise InputError(f"{name}: expected a numpy array [H,W] in millimetres, got {type(depth_mm).__name__}")
    d = depth_mm
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise InputError(f"{name}: expected a single-channel map [H,W], got shape {depth_mm.shape}")
    if d.dtype == np.bool_ or not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise InputError(f"{name}: expected a numeric depth map, got dtype {d.dtype}")
    if tuple(d.shape) != tuple(image_hw):
        raise InputError(f"{name}: depth is {d.shape[1]}x{d.shape[0]} px but the image is {image_hw[1]}x{image_hw[0]} px (register/resize the depth to the colour image)")
    d = d.astype(np.float32)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    valid = d[d > 0]
    if valid.size and float(np.median(valid)) < MIN_PLAUSIBLE_MEDIAN_DEPTH_MM:
        raise InputError(
            f"{name}: median depth {float(np.median(valid)):.3g} is implausible for millimetres "
            f"(< {MIN_PLAUSIBLE_MEDIAN_DEPTH_MM:g}); is it in metres? multiply by 1000 (or pass depth units 'm')"
        )
    return d


def read_depth(path: str | os.PathLike, image_hw: tuple[int, int], depth_scale: float | None = None, units: str | None = None) -> np.ndarray:
    """Read a depth file as float32 millimetres.

    uint16 PNG/TIFF: ``mm = value * depth_scale`` (BOP; ``depth_scale`` defaults to 1.0, i.e. the
    file is in mm). ``.npy``: a float/int array whose unit must be given with ``units`` ('mm' or 'm').
    An 8-bit or colour depth image is refused (it cannot hold metric depth). The size, channels and
    dtype are checked from the file's header against the image before anything is decoded.
    """
    import cv2

    path = Path(path)
    if units not in (None, "mm", "m"):
        raise InputError(f"depth units must be 'mm' or 'm', got {units!r}")
    scale = 1.0 if depth_scale is None else depth_scale
    if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)) or not math.isfinite(scale) or scale <= 0:
        raise InputError(f"{path}: depth_scale must be a positive number, got {depth_scale!r}")
    unit = 1000.0 if units == "m" else 1.0
    if path.suffix.lower() == ".npy":
        if units is None:
            raise InputError(f"{path}: a .npy depth map needs its unit: pass depth units 'mm' or 'm'")
        d = read_npy(path, InputError, max_pixels=MAX_IMAGE_PIXELS, hw=tuple(image_hw), what="depth")
        return check_depth(d.astype(np.float32) * np.float32(unit * float(scale)), image_hw, name=str(path))
    data = read_encoded(path, InputError, what="depth")
    hdr = image_header(data, str(path), InputError)
    if hdr.channels != 1:
        raise InputError(f"{path}: depth image must be single-channel, its {hdr.fmt} header declares {hdr.channels} channels")
    if hdr.bits == 8:
        raise InputError(f"{path}: 8-bit depth image cannot hold metric depth; expected uint16 (BOP: value * depth_scale = mm) or float")
    raw = decode_checked(data, str(path), cv2.IMREAD_UNCHANGED, InputError, channels=(1, 1), max_bits=32,
                         hw=tuple(image_hw), what="depth")
    if raw.ndim != 2 or raw.dtype == np.uint8:
        raise InputError(f"{path}: depth image decodes to {raw.dtype} {list(raw.shape)}; expected a single-channel uint16 or float map")
    return check_depth(raw.astype(np.float32) * np.float32(float(scale) * unit), image_hw, name=str(path))


# ----------------------------------------------------------------------------------------------------
# Camera intrinsics
# ----------------------------------------------------------------------------------------------------


def check_K(K, name: str = "K") -> np.ndarray:
    """3 x 3 OpenCV intrinsics (9 numbers accepted too): finite, fx, fy > 0, last row (0, 0, 1)."""
    try:
        k = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: intrinsics must be numbers, got {K!r:.80}") from None
    if k.size != 9:
        raise InputError(f"{name}: intrinsics must be a 3x3 matrix (or 9 numbers), got shape {k.shape}")
    k = k.reshape(3, 3)
    if not np.all(np.isfinite(k)):
        raise InputError(f"{name}: intrinsics contain NaN or inf: {k.tolist()}")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputError(f"{name}: fx and fy must be positive, got fx={k[0, 0]}, fy={k[1, 1]}")
    if not np.allclose(k[2], [0, 0, 1]):
        raise InputError(f"{name}: last row of K must be [0, 0, 1], got {k[2].tolist()}")
    return k


def parse_camera(raw, name: str, image_id: int | None = None) -> tuple[np.ndarray, float | None]:
    """(K, depth_scale or None) from one of the camera JSON forms.

    Accepted: ``{"cam_K": [9]}`` / ``{"K": [[3x3]]}`` / ``{"fx","fy","cx","cy"}`` (BOP camera.json),
    each with an optional ``depth_scale``; or a BOP ``scene_camera.json`` ``{"<image_id>": {...}}``
    (needs ``image_id`` unless it holds a single image).
    """
    if not isinstance(raw, dict):
        raise InputError(f"{name}: camera file must hold a JSON object, got {type(raw).__name__}")
    if not any(k in raw for k in ("cam_K", "K", "fx")):
        keys = [k for k in raw if str(k).lstrip("-").isdigit()]
        if not keys:
            raise InputError(f"{name}: no 'cam_K', 'K' or 'fx/fy/cx/cy' and no image-id keys (BOP scene_camera.json) found; keys: {list(raw)[:8]}")
        if image_id is None:
            if len(keys) != 1:
                raise InputError(f"{name}: scene_camera.json holds {len(keys)} images; say which with --image-id ID "
                                 "(clon detect; or name the image file by its id, e.g. 000003.png)")
            key = keys[0]
        else:
            key = str(int(image_id))
            if key not in raw:
                raise InputError(f"{name}: no entry for image id {image_id} (has {len(keys)} images, e.g. {keys[:5]})")
        return parse_camera(raw[key], f"{name}[{key}]")
    if "cam_K" in raw:
        K = check_K(raw["cam_K"], f"{name}: cam_K")
    elif "K" in raw:
        K = check_K(raw["K"], f"{name}: K")
    else:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in raw]
        if missing:
            raise InputError(f"{name}: missing {missing} for the intrinsics")
        K = check_K([[raw["fx"], 0, raw["cx"]], [0, raw["fy"], raw["cy"]], [0, 0, 1]], name)
    ds = raw.get("depth_scale")
    if ds is not None:
        if not isinstance(ds, (int, float)) or isinstance(ds, bool) or not math.isfinite(ds) or ds <= 0:
            raise InputError(f"{name}: depth_scale must be a positive number, got {ds!r}")
        ds = float(ds)
    return K, ds


def read_camera_json(path: str | os.PathLike):
    """The parsed JSON of a camera file (any form ``parse_camera`` reads)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: camera file not found")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None


def read_camera(path: str | os.PathLike, image_id: int | None = None) -> tuple[np.ndarray, float | None]:
    return parse_camera(read_camera_json(path), str(path), image_id)


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files of a folder, sorted by name."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise InputError(f"{folder}: no image files ({', '.join(IMAGE_EXTS)}) in this folder")
    return files
