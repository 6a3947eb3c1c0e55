"""The one image decode path (``read_image`` -> ``decode_image_bytes``): header pre-checks before OpenCV
decodes, for files as for request bodies; and the client's bounded reading of answers."""

from __future__ import annotations

import http.server
import threading
import zlib

import cv2
import numpy as np
import pytest

from clon.decode_check import max_encoded_bytes
from clon.runtime import inputs as rio
from clon.runtime.inputs import InputError
from clon.runtime.safe_decode import check_image_header, image_header


@pytest.fixture
def imdecode_calls(monkeypatch):
    calls, real = [], cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: calls.append(len(buf)) or real(buf, flags))
    return calls


def test_read_image_refuses_a_small_png_declaring_20000x20000_before_decoding(tmp_path, imdecode_calls, header_only_png):
    """Old read_image: cv2.imdecode first (1.2 GB for 20000 x 20000 RGB), the pixel limit after."""
    f = tmp_path / "bomb.png"
    f.write_bytes(header_only_png(20000, 20000, colour=2, bits=8))
    assert f.stat().st_size < 100
    with pytest.raises(InputError, match=r"bomb.png: PNG header declares 20000x20000 = 400.0 MP, exceeds the limit of 50 MP"):
        rio.read_image(f)
    assert imdecode_calls == []


@pytest.mark.parametrize("ext", [".png", ".jpg", ".tif", ".bmp", ".webp"])
@pytest.mark.parametrize("shape", [(37, 53, 3), (37, 53)])
def test_header_matches_what_opencv_decodes(ext, shape):
    img = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img)
    hdr = image_header(buf.tobytes(), "x")
    decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    assert (hdr.height, hdr.width) == decoded.shape[:2]
    assert rio.decode_image_bytes(buf.tobytes(), "x").shape == (37, 53, 3)


@pytest.mark.parametrize("ext", [".jpg", ".tif", ".bmp", ".webp"])
def test_every_format_is_refused_from_its_header_when_too_large(ext, imdecode_calls):
    ok, buf = cv2.imencode(ext, np.zeros((40, 60, 3), np.uint8))
    with pytest.raises(InputError, match="header declares 60x40 = 0.0 MP, exceeds the limit"):
        rio.decode_image_bytes(buf.tobytes(), "x", max_pixels=1000)
    assert imdecode_calls == []


def test_float_tiff_and_unknown_formats_are_refused_before_decoding(imdecode_calls, header_only_png):
    ok, buf = cv2.imencode(".tif", np.zeros((40, 60), np.float32))
    with pytest.raises(InputError, match="declares 32-bit samples"):
        rio.decode_image_bytes(buf.tobytes(), "x")
    ok, buf = cv2.imencode(".ppm", np.zeros((40, 60, 3), np.uint8))
    with pytest.raises(InputError, match="unrecognised format"):
        rio.decode_image_bytes(buf.tobytes(), "x")
    with pytest.raises(InputError, match="declares 7 channels"):
        check_image_header(image_header(header_only_png(40, 40, colour=2, bits=8), "x").__class__("TIFF", 40, 40, 7, 8), "x", 10 ** 6)
    assert imdecode_calls == []


def test_read_image_and_decode_image_bytes_agree(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (40, 60, 3), dtype=np.uint8)
    for name, img in [("c.png", rgb[..., ::-1]), ("a.png", np.dstack([rgb[..., ::-1], np.full((40, 60), 9, np.uint8)])),
                      ("16.png", rgb[..., ::-1].astype(np.uint16) * 257), ("g.bmp", rgb[..., 0])]:
        cv2.imwrite(str(tmp_path / name), img)
        np.testing.assert_array_equal(rio.read_image(tmp_path / name), rio.decode_image_bytes((tmp_path / name).read_bytes()))


def test_read_image_refuses_a_file_larger_than_any_image_within_the_limit(tmp_path, header_only_png):
    f = tmp_path / "big.png"
    f.write_bytes(header_only_png(40, 40, colour=2, bits=8) + bytes(max_encoded_bytes(1000)))
    with pytest.raises(InputError, match="larger than any image within"):
        rio.read_image(f, max_pixels=1000)


# ------------------------------------------------------------------------------------------- client


@pytest.fixture
def hostile_server():
    """Answers every GET with a fixed body."""
    answers = {}

    class H(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = answers["body"]
            self.send_response(answers.get("status", 200))
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}", answers
    srv.shutdown()
    srv.server_close()


def test_client_refuses_oversized_and_non_json_answers(hostile_server):
    from clon.runtime.client import DetectionClient, DetectionServerError

    url, answers = hostile_server
    answers["body"] = b"[" * 5000
    with pytest.raises(DetectionServerError, match="larger than 1000 bytes"):
        DetectionClient(url, timeout=5, max_response_bytes=1000).health()
    answers["body"] = b"<html>nope</html>"
    with pytest.raises(DetectionServerError, match="not JSON"):
        DetectionClient(url, timeout=5).health()
    answers["body"], answers["status"] = b"<html>", 502
    with pytest.raises(DetectionServerError, match="HTTP 502"):
        DetectionClient(url, timeout=5).health()


# ------------------------------------------------------------------- one header check for every reader


def test_every_image_like_reader_goes_through_the_one_header_check(tmp_path, monkeypatch):
    """RGB files, request images (the server's decode_image_bytes), depth, BOP rgb/depth/masks and
    onboarded templates all call clon.decode_check.check_image_header before OpenCV decodes."""
    from clon import decode_check
    from clon.artifacts import bop_dataset, object_set

    seen = []
    real = decode_check.check_image_header
    monkeypatch.setattr(decode_check, "check_image_header", lambda hdr, name, *a, **k: seen.append(name) or real(hdr, name, *a, **k))
    sd = tmp_path / "ds" / "test" / "000001"
    for sub in ("rgb", "depth", "mask_visib"):
        (sd / sub).mkdir(parents=True)
    cv2.imwrite(str(sd / "rgb" / "000000.png"), np.zeros((20, 30, 3), np.uint8))
    cv2.imwrite(str(sd / "depth" / "000000.png"), np.full((20, 30), 900, np.uint16))
    cv2.imwrite(str(sd / "mask_visib" / "000000_000000.png"), np.zeros((20, 30), np.uint8))
    (sd / "scene_camera.json").write_text('{"0": {"cam_K": [500, 0, 15, 0, 500, 10, 0, 0, 1], "depth_scale": 1.0}}')
    rgb, depth = sd / "rgb" / "000000.png", sd / "depth" / "000000.png"
    mask = sd / "mask_visib" / "000000_000000.png"
    ds = bop_dataset.BopDataset(tmp_path / "ds")
    readers = {
        str(rgb): [lambda: rio.read_image(rgb), lambda: ds.load_rgb(1, 0)],
        "request image": [lambda: rio.decode_image_bytes(rgb.read_bytes())],
        str(depth): [lambda: rio.read_depth(depth, (20, 30)), lambda: ds.load_depth_mm(1, 0)],
        str(mask): [lambda: ds.load_mask(1, 0, 0)],
    }
    for name, calls in readers.items():
        for call in calls:
            seen.clear()
            call()
            assert name in seen, (name, seen)
    seen.clear()
    object_set._read_png(mask, (20, 30), np.uint8)
    assert seen == [str(mask)]


def test_template_png_declaring_20000x20000_is_refused_before_decoding(tmp_path, imdecode_calls, header_only_png):
    from clon.artifacts import object_set

    f = tmp_path / "000000.png"
    f.write_bytes(header_only_png(20000, 20000, colour=2, bits=8))
    with pytest.raises(object_set.ObjectSetError, match=r"000000.png: missing or not a readable PNG \(PNG header declares 20000x20000"):
        object_set._read_png(f, (480, 640, 3), np.uint8)
    f.write_bytes(header_only_png(640, 481, colour=2, bits=8))
    with pytest.raises(object_set.ObjectSetError, match=r"template is 640x481 px but the image is 640x480 px"):
        object_set._read_png(f, (480, 640, 3), np.uint8)
    assert imdecode_calls == []


def test_a_header_that_lies_about_its_size_is_refused_after_decoding(tmp_path):
    """The declared size bounds the decode; what is decoded must then be that size."""
    ok, buf = cv2.imencode(".png", np.zeros((40, 60, 3), np.uint8))
    data = bytearray(buf.tobytes())
    data[16:24] = (60).to_bytes(4, "big") + (20).to_bytes(4, "big")  # IHDR says 60x20 (CRC left stale)
    with pytest.raises(InputError, match=r"x: (not a readable image|decodes to)"):
        rio.decode_image_bytes(bytes(data), "x")
