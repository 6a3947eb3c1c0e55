"""``DetectionClient.detect`` returns the same ``Detections`` record the local detector does, with its
random-weights flag, source, calibration and timings; a malformed answer is a named error. A stub HTTP
server plays ``clon serve`` (the real one is driven in test_detector_e2e.py)."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from clon.runtime.client import DetectionClient, DetectionServerError
from clon.runtime.detections import Detections


def _local() -> Detections:
    masks = np.zeros((2, 24, 32), bool)
    masks[0, 2:10, 3:12] = True
    masks[1, 12:20, 15:30] = True
    z = np.full(2, 0.3, np.float32)
    return Detections(boxes_xyxy=np.array([[3, 2, 12, 10], [15, 12, 30, 20]], np.float32), masks=masks,
                      scores=np.array([0.8, 0.4], np.float32), object_ids=np.array([1, 2], np.int64),
                      object_names=["duck", "mug"], s_sem=z, s_app=z, s_geo=z, proposal_scores=z,
                      prompt_ids=np.array([0, 0], np.int32), prompt_texts=["object"],
                      timings={"total": 1.5, "image_encoder": 1.0}, random_weights=True, image_hw=(24, 32),
                      calibration={"kept_per_prompt": 10.0, "threshold": 0.42})


@pytest.fixture
def stub():
    """A server answering POST /detect with ``state["answer"]`` (JSON); ``state["paths"]`` logs requests."""
    state = {"answer": None, "paths": []}

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self):
            self.rfile.read(int(self.headers["Content-Length"]))
            state["paths"].append(self.path)
            body = json.dumps(state["answer"]).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    state["url"] = f"http://127.0.0.1:{server.server_address[1]}"
    yield state
    server.shutdown()
    server.server_close()


def test_client_detect_returns_detections_with_their_labels_and_timings(stub):
    local = _local()
    rgb = np.zeros((24, 32, 3), np.uint8)
    stub["answer"] = {**local.to_json(with_masks=True), "server_time": 1.6}
    client = DetectionClient(stub["url"], timeout=10)
    dets = client.detect(rgb, with_masks=True)
    assert isinstance(dets, Detections) and stub["paths"] == ["/detect?masks=1"]
    assert dets.random_weights is True and dets.calibration == local.calibration and dets.source == "sam3"
    assert dets.timings["total"] == 1.5 and dets.timings["server"] == 1.6 and dets.timings["round_trip"] > 0
    assert dets.to_records() == local.to_records() and len(dets) == 2
    np.testing.assert_array_equal(dets.masks, local.masks)
    assert "RANDOM WEIGHTS" in str(dets) and "duck" in str(dets)
    # what the robot side does with it (robot/pick.py locate_target, robot/grasp.py record_mask)
    hits = [r for r in dets if r["name"] == "duck"]
    assert hits and hits[0]["mask"].shape == (24, 32) and hits[0]["bbox"] == [3.0, 2.0, 9.0, 8.0]
    stub["answer"] = local.to_json()
    light = client.detect(rgb)
    assert light.masks is None and stub["paths"][-1] == "/detect" and light.to_records() == local.to_records()


def test_client_refuses_a_malformed_answer_by_name(stub):
    stub["answer"] = {**_local().to_json(), "random_weights": None}
    with pytest.raises(DetectionServerError, match="/detect answer: 'random_weights' must be true or false"):
        DetectionClient(stub["url"], timeout=10).detect(np.zeros((24, 32, 3), np.uint8))
