"""A synthetic top-down camera frame for trying pick-and-place without hardware, and a STAND-IN detector.

The frame shows the table with ArUco markers at known table coordinates and one coloured box at a known
point, seen through a slightly tilted pinhole camera (so the homography is a real perspective one).
``ColourStandInDetector`` finds the coloured box by thresholding: it is NOT the CLON detector, only a
stand-in with the runtime's record format so the robot side can be exercised end to end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from clon.robot.table_calibration import DEFAULT_LAYOUT, BaseToTable, MarkerLayout

# Where the simulated robot stands: base origin at table (0.20, -0.05), its +x along the table's +y.
SIM_BASE = BaseToTable(xyz=(0.05, 0.20, 0.0), yaw_deg=-90.0)
SIM_IMAGE_SIZE = (640, 480)
TARGET_BGR = (40, 40, 220)  # a red box


@dataclass
class SimScene:
    image_bgr: np.ndarray
    table_to_pixel: np.ndarray  # 3x3 ground-truth homography
    target_xy: tuple[float, float]
    target_size: float


def camera_homography(width: int = SIM_IMAGE_SIZE[0], height: int = SIM_IMAGE_SIZE[1], tilt_deg: float = 6.0,
                      centre=(0.20, 0.15), distance: float = 0.75, focal_px: float = 820.0) -> np.ndarray:
    """Table (x, y, 0) -> pixel homography of a camera above ``centre`` looking down, tilted about x."""
    t = math.radians(tilt_deg)
    # camera axes in table frame: x_cam = table x, y_cam = -table y (image rows go down), z_cam = down
    r_down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    r_tilt = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(t), -math.sin(t)], [0.0, math.sin(t), math.cos(t)]])
    r_wc = r_down @ r_tilt  # columns: camera axes expressed in the table frame
    cam = np.array([centre[0], centre[1] - distance * math.sin(t), distance * math.cos(t)])
    r_cw = r_wc.T
    t_cw = -r_cw @ cam
    k = np.array([[focal_px, 0, width / 2], [0, focal_px, height / 2], [0, 0, 1.0]])
    h = k @ np.c_[r_cw[:, 0], r_cw[:, 1], t_cw]
    return h / h[2, 2]


def render_scene(target_xy=(0.20, 0.20), target_size: float = 0.035, yaw_deg: float = 15.0,
                 layout: MarkerLayout = DEFAULT_LAYOUT, seed: int = 0, target_width: float | None = None) -> SimScene:
    """Draw the table in a metric top view, then warp it through the camera homography. The box is
    ``target_size`` along ``yaw_deg`` (table frame) and ``target_width`` (default: the same) across it."""
    ppm = 1500.0  # top-view pixels per metre
    x0, y0, x1, y1 = -0.06, -0.06, 0.46, 0.36
    tw, th = int((x1 - x0) * ppm), int((y1 - y0) * ppm)
    rng = np.random.default_rng(seed)
    top = np.full((th, tw, 3), 200, np.uint8)
    top = np.clip(top.astype(int) + rng.integers(-6, 7, size=(th, tw, 1)), 0, 255).astype(np.uint8)

    def to_top(x, y):  # table metres -> top-view pixel (column, row); rows follow +y
        return (x - x0) * ppm, (y - y0) * ppm

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
    side = int(layout.marker_size * ppm)
    border = int(0.008 * ppm)
    for mid, (mx, my) in layout.markers.items():
        img = cv2.aruco.generateImageMarker(dictionary, mid, side)
        img = cv2.copyMakeBorder(img, border, border, border, border, cv2.BORDER_CONSTANT, value=255)
        # the top view has rows along +y, the camera flips y: pre-flip so markers read correctly in the frame
        img = cv2.flip(img, 0)
        c, r = to_top(mx, my)
        s = img.shape[0]
        r0, c0 = int(round(r - s / 2)), int(round(c - s / 2))
        top[r0 : r0 + s, c0 : c0 + s] = img[..., None]
    cx, cy = to_top(*target_xy)
    box = cv2.boxPoints(((cx, cy), (target_size * ppm, (target_width or target_size) * ppm), yaw_deg)).astype(np.int32)
    cv2.fillPoly(top, [box], TARGET_BGR)
    cv2.polylines(top, [box], True, (20, 20, 120), 2)
    # top-view pixel -> table metres -> camera pixel
    top_to_table = np.array([[1 / ppm, 0, x0], [0, 1 / ppm, y0], [0, 0, 1.0]])
    h = camera_homography()
    width, height = SIM_IMAGE_SIZE
    frame = cv2.warpPerspective(top, h @ top_to_table, (width, height), flags=cv2.INTER_AREA,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(90, 90, 90))
    return SimScene(frame, h, (float(target_xy[0]), float(target_xy[1])), target_size)


class ColourStandInDetector:
    """STAND-IN for the CLON runtime: the largest blob of the target colour, as a runtime-style record."""

    label = "stand-in colour detector (not CLON)"

    def __init__(self, name: str, bgr=TARGET_BGR, tolerance: int = 40) -> None:
        self.name = name
        self.bgr = np.array(bgr, dtype=int)
        self.tolerance = tolerance

    def __call__(self, rgb: np.ndarray) -> list[dict]:
        bgr = rgb[..., ::-1].astype(int)
        mask = (np.abs(bgr - self.bgr).max(axis=2) <= self.tolerance).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
        if n <= 1:
            return []
        i = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < 20:
            return []
        return [{"category_id": 1, "name": self.name, "bbox": [float(x), float(y), float(w), float(h)], "score": 1.0,
                 "mask": labels == i}]
