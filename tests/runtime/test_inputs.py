"""Bad-input handling of image/depth/camera reading: named errors or documented conversions."""

import json

import cv2
import numpy as np
import pytest

from clon.runtime import inputs as rio
from clon.runtime.inputs import InputError


@pytest.fixture
def rgb():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)


def test_read_image_conversions(tmp_path, rgb):
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])
    np.testing.assert_array_equal(rio.read_image(tmp_path / "c.png"), rgb)  # BGR -> RGB
    gray = rgb[..., 0]
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    np.testing.assert_array_equal(rio.read_image(tmp_path / "g.png"), np.repeat(gray[..., None], 3, 2))
    rgba = np.concatenate([rgb[..., ::-1], np.full((40, 60, 1), 7, np.uint8)], axis=2)
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    np.testing.assert_array_equal(rio.read_image(tmp_path / "a.png"), rgb)
    cv2.imwrite(str(tmp_path / "16.png"), rgb[..., ::-1].astype(np.uint16) * 257)
    np.testing.assert_array_equal(rio.read_image(tmp_path / "16.png"), rgb)  # 16 bit -> >> 8


def test_read_image_errors(tmp_path, rgb):
    with pytest.raises(InputError, match="not found"):
        rio.read_image(tmp_path / "missing.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        rio.read_image(tmp_path / "empty.png")
    ok, buf = cv2.imencode(".png", rgb)
    (tmp_path / "trunc.png").write_bytes(buf.tobytes()[:60])
    with pytest.raises(InputError, match="corrupt"):
        rio.read_image(tmp_path / "trunc.png")
    with pytest.raises(InputError, match="exceeds the limit"):
        rio.check_rgb(np.zeros((100, 100, 3), np.uint8), max_pixels=5000)
    with pytest.raises(InputError, match="too small"):
        rio.check_rgb(np.zeros((4, 100, 3), np.uint8))
    with pytest.raises(InputError, match="uint8"):
        rio.check_rgb(rgb.astype(np.uint16))
    with pytest.raises(InputError, match="numpy array"):
        rio.check_rgb([[1, 2, 3]])


def test_read_depth(tmp_path):
    d = np.full((40, 60), 5000, np.uint16)
    d[0, 0] = 0
    cv2.imwrite(str(tmp_path / "d.png"), d)
    mm = rio.read_depth(tmp_path / "d.png", (40, 60), depth_scale=0.1)  # BOP: value * depth_scale = mm
    assert mm.dtype == np.float32 and mm[1, 1] == pytest.approx(500.0) and mm[0, 0] == 0
    with pytest.raises(InputError, match="depth is 60x40 px but the image is 30x20"):
        rio.read_depth(tmp_path / "d.png", (20, 30))
    cv2.imwrite(str(tmp_path / "d8.png"), (d // 100).astype(np.uint8))
    with pytest.raises(InputError, match="8-bit"):
        rio.read_depth(tmp_path / "d8.png", (40, 60))
    m = np.full((40, 60), 0.8, np.float32)
    m[3, 3] = np.nan
    np.save(tmp_path / "m.npy", m)
    with pytest.raises(InputError, match="needs its unit"):
        rio.read_depth(tmp_path / "m.npy", (40, 60))
    got = rio.read_depth(tmp_path / "m.npy", (40, 60), units="m")
    assert got[0, 0] == pytest.approx(800.0) and got[3, 3] == 0  # NaN -> no measurement
    with pytest.raises(InputError, match="metres"):
        rio.read_depth(tmp_path / "m.npy", (40, 60), units="mm")
    with pytest.raises(InputError, match="single-channel"):
        rio.check_depth(np.zeros((40, 60, 3), np.float32), (40, 60))


def test_read_camera_forms(tmp_path):
    K = [[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]]
    (tmp_path / "a.json").write_text(json.dumps({"cam_K": sum(K, []), "depth_scale": 0.1}))
    k, ds = rio.read_camera(tmp_path / "a.json")
    np.testing.assert_array_equal(k, K)
    assert ds == 0.1
    (tmp_path / "b.json").write_text(json.dumps({"fx": 500, "fy": 510, "cx": 320, "cy": 240}))
    np.testing.assert_array_equal(rio.read_camera(tmp_path / "b.json")[0], K)
    (tmp_path / "sc.json").write_text(json.dumps({"0": {"cam_K": sum(K, []), "depth_scale": 1.0}, "5": {"cam_K": sum(K, []), "depth_scale": 0.1}}))
    assert rio.read_camera(tmp_path / "sc.json", image_id=5)[1] == 0.1
    with pytest.raises(InputError, match="say which"):
        rio.read_camera(tmp_path / "sc.json")
    with pytest.raises(InputError, match="no entry for image id 3"):
        rio.read_camera(tmp_path / "sc.json", image_id=3)
    (tmp_path / "bad.json").write_text(json.dumps({"cam_K": [1, 2, 3]}))
    with pytest.raises(InputError, match="3x3"):
        rio.read_camera(tmp_path / "bad.json")
    with pytest.raises(InputError, match="last row"):
        rio.check_K([[500, 0, 1], [0, 500, 1], [1, 0, 1]])
    with pytest.raises(InputError, match="positive"):
        rio.check_K([[-5, 0, 1], [0, 500, 1], [0, 0, 1]])
    (tmp_path / "nj.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        rio.read_camera(tmp_path / "nj.json")


# ------------------------------------------------------------------------------ depth: header before decode


def test_read_depth_refuses_a_png_declaring_20000x20000_before_decoding(tmp_path, no_decode, header_only_png):
    """Old read_depth: cv2.imdecode first (4.1 GB, 14 s for a 778 KB 16-bit PNG of 20000 x 20000), checks after."""
    import time

    f = tmp_path / "bomb.png"
    f.write_bytes(header_only_png(20000, 20000))
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"bomb.png: PNG header declares 20000x20000 = 400.0 MP, exceeds the limit of 50 MP"):
        rio.read_depth(f, (480, 640))
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("w, h, colour, bits, msg", [
    (640, 481, 0, 16, r"depth is 640x481 px but the image is 640x480 px \(refused before decoding"),
    (640, 480, 2, 16, "must be single-channel, its PNG header declares 3 channels"),
    (640, 480, 0, 8, "8-bit depth image cannot hold metric depth"),
])
def test_read_depth_checks_size_and_channels_from_the_header(tmp_path, no_decode, w, h, colour, bits, msg, header_only_png):
    f = tmp_path / "d.png"
    f.write_bytes(header_only_png(w, h, colour, bits))
    with pytest.raises(InputError, match=msg):
        rio.read_depth(f, (480, 640))


def _npy_with_header(path, header: dict, data: bytes = b"") -> None:
    """A .npy file whose header says what we like (np.save cannot write a lying one)."""
    np.lib.format.write_array_header_1_0(f := open(path, "wb"), header)
    f.write(data)
    f.close()


@pytest.mark.parametrize("make, msg", [
    (lambda p: np.save(p, np.array([["1.5"] * 60] * 40)), r"dtype <U3 \(expected a real float or integer map\)"),
    (lambda p: np.save(p, np.full((40, 60), 800 + 1j, np.complex64)), r"dtype complex64 \(expected a real float"),
    (lambda p: np.save(p, np.ones((40, 60), bool)), r"dtype bool \(expected a real float"),
    (lambda p: np.save(p, np.array([None] * 2400, object).reshape(40, 60), allow_pickle=True), "object, structured and pickled"),
    (lambda p: np.save(p, np.ones((40, 60, 3), np.float32)), r"shape \(40, 60, 3\) \(expected a single-channel map"),
    (lambda p: np.save(p, np.ones((41, 60), np.float32)), r"depth is 60x41 px but the image is 60x40 px \(refused before reading"),
    (lambda p: _npy_with_header(p, {"descr": "<f8", "fortran_order": False, "shape": (20000, 20000)}),
     r"declares 20000x20000 = 400.0 MP, exceeds the limit of 50 MP \(refused before reading\)"),
    (lambda p: _npy_with_header(p, {"descr": "<f4", "fortran_order": False, "shape": (40, 60)}, b"\0" * 100),
     "holds 100 data bytes, its header declares 9600"),
    (lambda p: p.write_bytes(b"PK\x03\x04 an npz, not an npy"), "no valid .npy header"),
])
def test_npy_depth_is_checked_from_its_header_before_loading(tmp_path, make, msg, monkeypatch):
    """Old read_depth: np.load then np.asarray(float32): a complex map lost its imaginary part silently, a map
    of strings raised a ValueError traceback (or parsed "1.5" as a number)."""
    p = tmp_path / "d.npy"
    make(p)
    monkeypatch.setattr(np, "load", lambda *a, **k: pytest.fail("np.load called"))
    with pytest.raises(InputError, match=msg):
        rio.read_depth(p, (40, 60), units="mm")


@pytest.mark.parametrize("scale", [float("nan"), float("inf"), 0.0, -1.0, "0.1", True])
@pytest.mark.parametrize("name", ["d.npy", "d.png"])
def test_depth_scale_must_be_positive_and_finite_on_every_path(tmp_path, scale, name):
    """Old .npy path: depth * nan = nan, then check_depth zeroed it: a depth map of nothing, no error."""
    p = tmp_path / name
    if name.endswith(".npy"):
        np.save(p, np.full((40, 60), 800.0, np.float32))
    else:
        cv2.imwrite(str(p), np.full((40, 60), 800, np.uint16))
    with pytest.raises(InputError, match="depth_scale must be a positive number"):
        rio.read_depth(p, (40, 60), depth_scale=scale, units="mm")
    assert rio.read_depth(p, (40, 60), depth_scale=0.5, units="mm")[0, 0] == pytest.approx(400.0)


def test_fortran_order_and_big_endian_npy_depth_read_as_saved(tmp_path):
    d = np.asfortranarray(np.arange(2400, dtype=">f8").reshape(40, 60) + 500)
    np.save(tmp_path / "f.npy", d)
    np.testing.assert_array_equal(rio.read_depth(tmp_path / "f.npy", (40, 60), units="mm"), d.astype(np.float32))


def test_image_size_reads_the_header_only(tmp_path, no_decode, header_only_png):
    f = tmp_path / "big.png"
    f.write_bytes(header_only_png(640, 480, colour=2, bits=8))
    assert rio.image_size(f) == (480, 640)
