"""``clon serve``: the detection server of the paper's server-client setup (stdlib ``http.server``).

Endpoints (127.0.0.1 by default — expose it on a network only on purpose, there is no auth):

* ``GET /health`` -> ``{"status": "ok", "objects": [...], "random_weights": bool}``
* ``POST /detect`` with either
    - ``Content-Type: application/x-npz``: ``np.savez`` of ``rgb`` (uint8 [H,W,3]) and optionally
      ``depth_mm`` (float [H,W], millimetres) and ``K`` (3 x 3) — what ``DetectionClient`` sends;
    - ``Content-Type: image/png`` / ``image/jpeg``: an encoded RGB image (RGB-only detection), e.g.
      ``curl --data-binary @img.png -H 'Content-Type: image/png' http://127.0.0.1:8765/detect``.
  ``?masks=1`` adds RLE segmentations. Answer: ``Detections.to_json()``.

Bad requests get a 4xx with ``{"error": message}`` (400 bad input, 404, 405, 411 no length,
413 too large, 415 unknown type); an internal failure answers 500 with the message. The server keeps
serving after every error. Requests are handled one at a time (one set of ORT sessions).
"""

from __future__ import annotations

import io
import json
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlparse

import numpy as np

from clon.errors import ClonError
from clon.runtime.io import InputError, decode_image_bytes

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
MAX_BODY_BYTES = 64 * 1024 * 1024  # a 4k RGB-D frame as npz is ~60 MB; bigger requests are refused
NPZ_TYPES = ("application/x-npz", "application/npz", "application/octet-stream+npz")
IMAGE_TYPES = ("image/png", "image/jpeg", "image/jpg", "image/tiff", "image/bmp", "image/webp")


class HttpError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def parse_npz(body: bytes, max_pixels: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """npz request body -> (rgb, depth_mm, K); pickles are refused."""
    try:
        with np.load(io.BytesIO(body), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:
        raise InputError(f"request body is not a readable .npz archive ({type(exc).__name__}: {exc})") from None
    if "rgb" not in arrays:
        raise InputError(f"request npz needs an 'rgb' array, got {sorted(arrays)}")
    unknown = set(arrays) - {"rgb", "depth_mm", "K"}
    if unknown:
        raise InputError(f"request npz has unknown arrays {sorted(unknown)} (allowed: rgb, depth_mm, K)")
    rgb = arrays["rgb"]
    if rgb.ndim >= 2 and rgb.shape[0] * rgb.shape[1] > max_pixels:
        raise InputError(f"request image of {rgb.shape[1]}x{rgb.shape[0]} exceeds the server's limit of {max_pixels} pixels")
    return rgb, arrays.get("depth_mm"), arrays.get("K")


def make_handler(detector, max_body_bytes: int = MAX_BODY_BYTES, log=None):
    lock = threading.Lock()
    max_pixels = int(detector.config.max_image_pixels)

    class Handler(BaseHTTPRequestHandler):
        server_version = "clon-serve/1"
        protocol_version = "HTTP/1.1"

        def log_message(self, fmt, *args):  # one line per request on stderr (or the given log)
            if log is not None:
                log(f"{self.address_string()} {fmt % args}")

        def _send(self, status: int, obj: dict) -> None:
            data = json.dumps(obj).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def _error(self, status: int, message: str) -> None:
            self._send(status, {"error": message, "status": status})

        def do_GET(self):
            path = urlparse(self.path).path
            if path == "/health":
                self._send(200, {
                    "status": "ok",
                    "objects": [{"obj_id": int(i), "name": n} for i, n in zip(detector.templates.obj_ids, detector.templates.names)],
                    "random_weights": bool(detector.random_weights),
                })
            elif path == "/detect":
                self._error(405, "use POST /detect with an image or npz body")
            else:
                self._error(404, f"no endpoint {path} (endpoints: GET /health, POST /detect)")

        def do_POST(self):
            url = urlparse(self.path)
            try:
                length = self.headers.get("Content-Length")
                if url.path != "/detect":
                    self._discard(length)
                    raise HttpError(404, f"no endpoint {url.path} (endpoints: GET /health, POST /detect)")
                if length is None:
                    raise HttpError(411, "Content-Length header required")
                try:
                    n = int(length)
                except ValueError:
                    raise HttpError(400, f"bad Content-Length {length!r}") from None
                if n > max_body_bytes:
                    self.close_connection = True  # do not read a body this large
                    raise HttpError(413, f"request body of {n} bytes exceeds the limit of {max_body_bytes} bytes")
                if n == 0:
                    raise HttpError(400, "empty request body (send an image or an npz)")
                body = self.rfile.read(n)
                ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
                if ctype in NPZ_TYPES:
                    rgb, depth, K = parse_npz(body, max_pixels)
                elif ctype in IMAGE_TYPES:
                    rgb, depth, K = decode_image_bytes(body, "request image", max_pixels), None, None
                else:
                    raise HttpError(415, f"Content-Type {ctype or '(none)'} not supported; use application/x-npz or {', '.join(IMAGE_TYPES[:2])}")
                with_masks = parse_qs(url.query).get("masks", ["0"])[0] in ("1", "true", "yes")
                t0 = time.perf_counter()
                with lock:
                    dets = detector(rgb, depth_mm=depth, K=K)
                out = dets.to_json(with_masks=with_masks)
                out["server_time"] = time.perf_counter() - t0
                self._send(200, out)
            except HttpError as exc:
                self._error(exc.status, str(exc))
            except ClonError as exc:
                self._error(400, str(exc))
            except Exception as exc:  # a bug: answer, log, keep serving
                print(f"clon serve: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
                self._error(500, f"internal error: {type(exc).__name__}: {exc}")

        def _discard(self, length) -> None:
            try:
                n = int(length or 0)
            except ValueError:
                n = 0
            if 0 < n <= max_body_bytes:
                self.rfile.read(n)
            elif n:
                self.close_connection = True

    return Handler


def make_server(detector, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, max_body_bytes: int = MAX_BODY_BYTES, log=None) -> ThreadingHTTPServer:
    """Bind (port 0 = any free port; read ``server.server_address``) without starting to serve."""
    try:
        server = ThreadingHTTPServer((host, port), make_handler(detector, max_body_bytes, log))
    except OSError as exc:
        raise ClonError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    server.daemon_threads = True
    return server
