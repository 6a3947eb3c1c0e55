"""One frame from the top-down camera: an OpenCV camera index or an image file (BGR uint8)."""

from __future__ import annotations

import cv2
import numpy as np

from clon import decode_check
from clon.errors import ClonError


class CameraError(ClonError):
    pass


def capture_frame(image: str | None = None, camera: int | None = None, warmup: int = 5) -> np.ndarray:
    if image is not None:
        return decode_check.read_image_file(image, cv2.IMREAD_COLOR, CameraError)
    if camera is None:
        raise CameraError("no frame source: pass --image FILE or --camera INDEX")
    cap = cv2.VideoCapture(int(camera))
    try:
        if not cap.isOpened():
            raise CameraError(f"camera index {camera} could not be opened (not connected, or in use)")
        frame = None
        for _ in range(max(1, warmup)):  # let auto-exposure settle on webcams such as the C920
            ok, frame = cap.read()
            if not ok:
                raise CameraError(f"camera index {camera} opened but returned no frame")
        return frame
    finally:
        cap.release()
