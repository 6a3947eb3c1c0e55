"""The robot's own image readers (camera frame from a file, pick depth) check the header before decoding,
like every other image clon reads: a small file declaring a huge image is refused, never decoded."""

from __future__ import annotations

import numpy as np
import pytest

from clon.errors import ClonError
from clon.robot.camera import CameraError, capture_frame
from clon.robot.run_pick import load_depth


def test_camera_image_bomb_is_refused_from_its_header(tmp_path, no_decode, header_only_png):
    (tmp_path / "frame.png").write_bytes(header_only_png(20000, 20000, colour=2, bits=8))
    with pytest.raises(CameraError, match="exceeds|limit"):
        capture_frame(image=str(tmp_path / "frame.png"))


def test_pick_depth_bomb_and_bad_npy_are_refused_before_reading(tmp_path, no_decode, header_only_png):
    (tmp_path / "depth.png").write_bytes(header_only_png(20000, 20000))
    with pytest.raises(ClonError, match="exceeds|limit"):
        load_depth(str(tmp_path / "depth.png"))
    np.save(tmp_path / "s.npy", np.array([["a", "b"], ["c", "d"]]))
    with pytest.raises(ClonError, match="dtype"):
        load_depth(str(tmp_path / "s.npy"))


def test_pick_depth_reads_png_mm_and_npy_m(tmp_path):
    import cv2

    mm = np.full((4, 5), 500, np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    assert np.allclose(load_depth(str(tmp_path / "d.png")), 0.5)
    np.save(tmp_path / "d.npy", np.full((4, 5), 0.25, np.float32))
    assert np.allclose(load_depth(str(tmp_path / "d.npy")), 0.25)
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(ClonError, match="depth"):
        load_depth(str(tmp_path / "c.png"))
