"""Client of ``clon serve`` (stdlib only), used by the robot side:

    client = DetectionClient("http://127.0.0.1:8765")
    dets = client.detect(rgb, depth_mm=depth, K=K)   # a Detections, as the local Detector returns
    print(dets)                                      # table: name, score, box; says RANDOM WEIGHTS if so
    for d in dets:                                   # records {category_id, name, bbox [x,y,w,h], score, ...}
        ...
"""

from __future__ import annotations

import io
import json
import time
import urllib.error
import urllib.request

import numpy as np

from clon.errors import ClonError


class DetectionServerError(ClonError):
    """The server refused the request (4xx/5xx, message included) or could not be reached."""


MAX_RESPONSE_BYTES = 256 * 1024 * 1024  # detections with RLE masks of a 4k frame stay far below this


def _read_capped(resp, limit: int, where: str) -> bytes:
    data = resp.read(limit + 1)
    if len(data) > limit:
        raise DetectionServerError(f"{where}: answer is larger than {limit} bytes; refused")
    return data


class DetectionClient:
    def __init__(self, url: str = "http://127.0.0.1:8765", timeout: float = 120.0, max_response_bytes: int = MAX_RESPONSE_BYTES):
        self.url = url.rstrip("/")
        self.timeout = float(timeout)
        self.max_response_bytes = int(max_response_bytes)

    def _request(self, path: str, body: bytes | None = None, content_type: str | None = None) -> dict:
        req = urllib.request.Request(self.url + path, data=body, method="POST" if body is not None else "GET")
        if content_type:
            req.add_header("Content-Type", content_type)
        where = self.url + path
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                data = _read_capped(resp, self.max_response_bytes, where)
        except urllib.error.HTTPError as exc:
            try:
                msg = json.loads(_read_capped(exc, 1 << 20, where).decode()).get("error", exc.reason)
            except (ValueError, AttributeError, OSError, DetectionServerError):
                msg = exc.reason
            raise DetectionServerError(f"{where}: HTTP {exc.code}: {msg}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise DetectionServerError(f"{where}: cannot reach the detection server ({getattr(exc, 'reason', exc)})") from None
        try:
            out = json.loads(data.decode())
        except (UnicodeDecodeError, ValueError):
            raise DetectionServerError(f"{where}: answer is not JSON ({data[:60]!r})") from None
        if not isinstance(out, dict):
            raise DetectionServerError(f"{where}: expected a JSON object, got {type(out).__name__}")
        return out

    def health(self) -> dict:
        return self._request("/health")

    def detect_full(self, rgb: np.ndarray, depth_mm: np.ndarray | None = None, K: np.ndarray | None = None, with_masks: bool = False) -> dict:
        """The whole answer: detections, timings, counts, weights, random_weights."""
        arrays = {"rgb": np.ascontiguousarray(rgb)}
        if depth_mm is not None:
            arrays["depth_mm"] = np.asarray(depth_mm, dtype=np.float32)
        if K is not None:
            arrays["K"] = np.asarray(K, dtype=np.float64)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return self._request("/detect" + ("?masks=1" if with_masks else ""), buf.getvalue(), "application/x-npz")

    def detect(self, rgb: np.ndarray, depth_mm: np.ndarray | None = None, K: np.ndarray | None = None,
               with_masks: bool = False):
        """The server's detections as the same ``Detections`` record the local ``Detector`` returns (best
        first; its random-weights flag, source, calibration and timings included, plus ``server`` and
        ``round_trip`` seconds). Iterating it gives the records {category_id, name, bbox, score, ...}.
        Masks travel only with ``with_masks=True`` (else ``masks`` is None)."""
        from clon.runtime.detections import Detections, DetectionsFormatError

        t0 = time.perf_counter()
        answer = self.detect_full(rgb, depth_mm, K, with_masks)
        round_trip = time.perf_counter() - t0
        try:
            dets = Detections.from_json(answer, where=f"{self.url}/detect answer")
        except DetectionsFormatError as exc:
            raise DetectionServerError(str(exc)) from None
        if isinstance(answer.get("server_time"), (int, float)) and not isinstance(answer.get("server_time"), bool):
            dets.timings["server"] = float(answer["server_time"])
        dets.timings["round_trip"] = round_trip
        return dets
