"""Camera-to-table calibration (a homography from ArUco markers) and the robot-base-to-table transform.

A fixed top-down camera sees the table plane; four or more ArUco markers at known table coordinates
give the pixel -> table homography. Marker centres are taken at the intersection of their diagonals,
which is exactly where a homography maps the printed centre, so marker orientation does not matter.
Where the robot stands on the table is a separate, small file (``BaseToTable``) so moving the camera
and moving the arm are recalibrated independently.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from clon.errors import ClonError
from clon.fileio import DuplicateKeyError, loads_json_strict, write_json_atomic
from clon.runtime.viz import draw_banner


class TableCalibrationError(ClonError):
    pass


DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_5X5_100", "DICT_6X6_50", "DICT_ARUCO_ORIGINAL")


def _dictionary(name: str):
    if name not in DICTIONARIES:
        raise TableCalibrationError(f"unknown ArUco dictionary {name!r}; expected one of {list(DICTIONARIES)}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@dataclass
class MarkerLayout:
    """Where the markers lie on the table: id -> centre (x, y) in metres, table frame."""

    markers: dict[int, tuple[float, float]]
    dictionary: str = "DICT_4X4_50"
    marker_size: float = 0.04  # m, edge of the black square (used for drawing the synthetic scene)

    def to_json(self) -> dict:
        return {
            "dictionary": self.dictionary,
            "marker_size_m": self.marker_size,
            "markers": {str(k): list(v) for k, v in sorted(self.markers.items())},
        }

    @classmethod
    def from_json(cls, data: dict, source: str = "<memory>") -> "MarkerLayout":
        try:
            markers = {int(k): (float(v[0]), float(v[1])) for k, v in data["markers"].items()}
            layout = cls(markers, str(data.get("dictionary", "DICT_4X4_50")), float(data.get("marker_size_m", 0.04)))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise TableCalibrationError(
                f"{source}: a marker layout needs {{'markers': {{id: [x_m, y_m]}}, 'dictionary', 'marker_size_m'}} ({exc})"
            ) from None
        if len(layout.markers) < 4:
            raise TableCalibrationError(f"{source}: needs at least 4 markers, got {len(layout.markers)}")
        _dictionary(layout.dictionary)
        return layout

    @classmethod
    def load(cls, path: str | Path) -> "MarkerLayout":
        return cls.from_json(_read_json(path, "marker layout"), str(path))


# A default layout: four markers at the corners of a 40 cm x 30 cm area in front of the robot.
DEFAULT_LAYOUT = MarkerLayout({0: (0.0, 0.0), 1: (0.40, 0.0), 2: (0.40, 0.30), 3: (0.0, 0.30)})


@dataclass
class TableCalibration:
    """Pixel -> table homography (table metres, z = 0 on the table top)."""

    homography: np.ndarray  # 3x3, maps homogeneous pixels (u, v, 1) to table (x, y, 1)
    image_size: tuple[int, int]  # (width, height) the calibration was made at
    marker_ids: list[int] = field(default_factory=list)
    rms_error_m: float = 0.0

    def pixel_to_table(self, uv) -> np.ndarray:
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        h = np.c_[uv, np.ones(len(uv))] @ self.homography.T
        return h[:, :2] / h[:, 2:3]

    def table_to_pixel(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        h = np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(self.homography).T
        return h[:, :2] / h[:, 2:3]

    def check_image_size(self, width: int, height: int, what: str = "frame") -> None:
        if (width, height) != tuple(self.image_size):
            raise TableCalibrationError(
                f"{what} is {width}x{height} px but the table calibration was made at "
                f"{self.image_size[0]}x{self.image_size[1]} px; recalibrate or capture at that size"
            )

    def to_json(self) -> dict:
        return {
            "kind": "clon.table_homography",
            "homography_pixel_to_table": self.homography.tolist(),
            "image_size": list(self.image_size),
            "marker_ids": self.marker_ids,
            "rms_error_m": self.rms_error_m,
        }

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(path, self.to_json(), indent=4)

    @classmethod
    def load(cls, path: str | Path) -> "TableCalibration":
        data = _read_json(path, "table calibration")
        try:
            if data.get("kind") != "clon.table_homography":
                raise ValueError(f"kind is {data.get('kind')!r}, expected 'clon.table_homography'")
            h = np.asarray(data["homography_pixel_to_table"], dtype=float)
            if h.shape != (3, 3) or not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-18:
                raise ValueError(f"homography must be a finite invertible 3x3, got shape {h.shape}")
            w, hgt = (int(v) for v in data["image_size"])
        except (KeyError, TypeError, ValueError) as exc:
            raise TableCalibrationError(f"{path}: not a table calibration ({exc})") from None
        return cls(h, (w, hgt), [int(i) for i in data.get("marker_ids", [])], float(data.get("rms_error_m", 0.0)))


@dataclass
class BaseToTable:
    """Pose of the table frame in the robot base frame: p_base = Rz(yaw) p_table + xyz."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0

    def matrix(self) -> np.ndarray:
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        t = np.eye(4)
        t[:2, :2] = [[c, -s], [s, c]]
        t[:3, 3] = self.xyz
        return t

    def table_to_base(self, xy, z: float = 0.0) -> np.ndarray:
        """A table point (x, y) at height z above the table top -> base-frame point (m)."""
        p = self.matrix() @ np.array([float(xy[0]), float(xy[1]), float(z), 1.0])
        return p[:3]

    def to_json(self) -> dict:
        return {"kind": "clon.base_to_table", "xyz_m": list(self.xyz), "yaw_deg": self.yaw_deg}

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(path, self.to_json(), indent=4)

    @classmethod
    def load(cls, path: str | Path) -> "BaseToTable":
        data = _read_json(path, "base-to-table transform")
        try:
            if data.get("kind") != "clon.base_to_table":
                raise ValueError(f"kind is {data.get('kind')!r}, expected 'clon.base_to_table'")
            xyz = tuple(float(v) for v in data["xyz_m"])
            if len(xyz) != 3:
                raise ValueError("xyz_m needs 3 numbers")
            return cls(xyz, float(data["yaw_deg"]))  # type: ignore[arg-type]
        except (KeyError, TypeError, ValueError) as exc:
            raise TableCalibrationError(f"{path}: not a base-to-table transform ({exc})") from None


def _read_json(path: str | Path, what: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise TableCalibrationError(f"{what} file {str(path)!r} not found")
    try:
        data = loads_json_strict(path.read_bytes().decode("utf-8"))
    except DuplicateKeyError as exc:  # json.loads would keep the last one: the file means two things
        raise TableCalibrationError(f"{path}: {exc} in one JSON object of the {what}; each key may appear once") \
            from None
    except UnicodeDecodeError:
        raise TableCalibrationError(f"{path}: a binary file, not UTF-8 text; expected a {what} JSON object") from None
    except OSError as exc:
        raise TableCalibrationError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise TableCalibrationError(f"{path}: not valid JSON ({exc}); expected a {what} JSON object") from None
    except RecursionError:
        raise TableCalibrationError(f"{path}: JSON nested too deeply; expected a {what} JSON object") from None
    if not isinstance(data, dict):
        raise TableCalibrationError(f"{path}: expected a {what} JSON object, got {type(data).__name__}")
    return data


def detect_markers(image_bgr: np.ndarray, dictionary: str = "DICT_4X4_50") -> dict[int, np.ndarray]:
    """ArUco detection: id -> 4x2 corner pixels."""
    gray = image_bgr if image_bgr.ndim == 2 else cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    detector = cv2.aruco.ArucoDetector(_dictionary(dictionary), cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2).astype(float) for i, c in zip(ids.ravel(), corners)}


def marker_centre(corners: np.ndarray) -> np.ndarray:
    """Intersection of the two diagonals (the projective image of the square's centre)."""
    p0, p1, p2, p3 = (np.append(c, 1.0) for c in corners)
    x = np.cross(np.cross(p0, p2), np.cross(p1, p3))
    return x[:2] / x[2]


def calibrate_table(image_bgr: np.ndarray, layout: MarkerLayout) -> TableCalibration:
    """Fit the pixel -> table homography from the layout's markers seen in one image."""
    found = detect_markers(image_bgr, layout.dictionary)
    used = sorted(set(found) & set(layout.markers))
    if len(used) < 4:
        raise TableCalibrationError(
            f"need at least 4 of the layout's ArUco markers {sorted(layout.markers)} ({layout.dictionary}) in the "
            f"image, found {sorted(found)}; check lighting, focus and that the whole work area is in view"
        )
    px = np.array([marker_centre(found[i]) for i in used])
    xy = np.array([layout.markers[i] for i in used])
    h, _ = cv2.findHomography(px, xy, method=0)
    if h is None or not np.isfinite(h).all():
        raise TableCalibrationError(f"markers {used} are degenerate (collinear?): no homography")
    height, width = image_bgr.shape[:2]
    cal = TableCalibration(h, (width, height), used)
    err = np.linalg.norm(cal.pixel_to_table(px) - xy, axis=1)
    cal.rms_error_m = float(np.sqrt(np.mean(err**2)))
    return cal


def check_image(
    image_bgr: np.ndarray,
    cal: TableCalibration,
    layout: MarkerLayout,
    grid_step: float = 0.05,
    base: BaseToTable | None = None,
) -> np.ndarray:
    """The frame with detected markers, their ids, the table grid and (optionally) the robot base drawn on."""
    out = image_bgr.copy() if image_bgr.ndim == 3 else cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    found = detect_markers(image_bgr, layout.dictionary)
    if found:
        cv2.aruco.drawDetectedMarkers(out, [c.reshape(1, 4, 2).astype(np.float32) for c in found.values()],
                                      np.array(list(found), dtype=np.int32).reshape(-1, 1))
    xs = [p[0] for p in layout.markers.values()]
    ys = [p[1] for p in layout.markers.values()]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    for x in np.arange(math.floor(x0 / grid_step) * grid_step, x1 + 1e-9, grid_step):
        a, b = cal.table_to_pixel([[x, y0], [x, y1]])
        cv2.line(out, tuple(int(v) for v in a), tuple(int(v) for v in b), (0, 200, 0), 1, cv2.LINE_AA)
    for y in np.arange(math.floor(y0 / grid_step) * grid_step, y1 + 1e-9, grid_step):
        a, b = cal.table_to_pixel([[x0, y], [x1, y]])
        cv2.line(out, tuple(int(v) for v in a), tuple(int(v) for v in b), (0, 200, 0), 1, cv2.LINE_AA)
    for mid, (x, y) in layout.markers.items():
        u, v = cal.table_to_pixel([[x, y]])[0]
        cv2.drawMarker(out, (int(u), int(v)), (0, 0, 255), cv2.MARKER_CROSS, 14, 2)
        cv2.putText(out, f"{mid}:({x:.2f},{y:.2f})", (int(u) + 6, int(v) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 255), 1, cv2.LINE_AA)
    if base is not None:
        # The base origin in table coordinates: invert p_base = R p_table + t at p_base = 0.
        inv = np.linalg.inv(base.matrix())
        bx, by = inv[:2, 3]
        u, v = cal.table_to_pixel([[bx, by]])[0]
        cv2.circle(out, (int(u), int(v)), 8, (255, 0, 0), 2)
        cv2.putText(out, "robot base", (int(u) + 10, int(v)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 0, 0), 1)
    return draw_banner(out, f"rms {cal.rms_error_m * 1000:.2f} mm, markers {cal.marker_ids}")
