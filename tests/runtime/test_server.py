"""``clon serve`` under hostile input: every exploit of the hardening issue has a regression test here
(each fails on the pre-hardening server), plus a hypothesis fuzz of methods, headers and bodies.

In-process server on a toy bundle with a fixed proposal source (fast); memory is measured in
``test_runtime_server_load.py`` on a server in its own process.
"""

from __future__ import annotations

import contextlib
import io
import json
import socket
import threading
import time
import zipfile

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clon.benchmarks.latency.server_load import good_npz, npz_bomb, object_npz, raw_request, send_raw, toy_proposals, toy_server_bundle

REQUEST_TIMEOUT = 1.0


@pytest.fixture(scope="module")
def detector(tmp_path_factory):
    import os

    from clon.runtime.detector import Detector, DetectorConfig

    tmp = tmp_path_factory.mktemp("server")
    os.environ.setdefault("CLON_CACHE", str(tmp / "cache"))
    return Detector.from_bundle(toy_server_bundle(tmp / "toy.clon"), DetectorConfig(tau_match=0.0), proposal_source=toy_proposals)


@pytest.fixture(scope="module")
def served(detector):
    """(port, log lines) of a running server with a 1 s request timeout."""
    from clon.runtime.server import ServerLimits, make_server

    lines: list[str] = []
    limits = ServerLimits(max_body_bytes=8 << 20, body_budget_bytes=16 << 20, request_timeout=REQUEST_TIMEOUT, max_connections=32)
    server = make_server(detector, "127.0.0.1", 0, limits=limits, log=lines.append)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address[1], lines
    server.shutdown()
    server.server_close()


def post(port, body, ctype="application/x-npz", **headers):
    return send_raw(port, raw_request("POST", "/detect", {"Content-Type": ctype, "Content-Length": str(len(body)), **headers}, body))


def health(port) -> int:
    return send_raw(port, raw_request("GET", "/health", {}), timeout=5, method="GET")[0]


def header_only_png(w: int, h: int) -> bytes:
    ok, png = cv2.imencode(".png", np.zeros((20, 20, 3), np.uint8))
    data = bytearray(png.tobytes())
    data[16:24] = w.to_bytes(4, "big") + h.to_bytes(4, "big")
    crc = __import__("zlib").crc32(bytes(data[12:29]))
    data[29:33] = crc.to_bytes(4, "big")
    return bytes(data)


@pytest.fixture
def imdecode_calls(monkeypatch):
    calls = []
    real = cv2.imdecode

    def spy(buf, flags):
        calls.append(len(buf))
        return real(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", spy)
    return calls


# -------------------------------------------------------------------------------------- good requests


def test_good_npz_and_png_answer_200_on_one_keep_alive_connection(served):
    import http.client

    port, _ = served
    ok, png = cv2.imencode(".png", np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8))
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    for body, ctype in ((good_npz(), "application/x-npz"), (png.tobytes(), "image/png")):
        conn.request("POST", "/detect", body=body, headers={"Content-Type": ctype})
        r = conn.getresponse()
        out = json.loads(r.read())
        assert r.status == 200 and len(out["detections"]) == 2, out
    conn.close()


# -------------------------------------------------------------------------------------- Content-Length


def test_content_length_minus_one_is_refused_before_reading(served):
    """Old server: rfile.read(-1) buffered until EOF (8.9 GB seen); the client here never closes."""
    port, _ = served
    t0 = time.monotonic()  # send_raw keeps its side open: the old server blocked until the 5 s timeout (status 0)
    status, body, _ = send_raw(port, raw_request("POST", "/detect", {"Content-Type": "application/x-npz", "Content-Length": "-1"}, bytes(64 << 10)), timeout=5)
    assert status == 400 and "bad Content-Length '-1'" in body["error"], body
    assert time.monotonic() - t0 < 2


@pytest.mark.parametrize("headers,status,match", [
    ({}, 411, "Content-Length header required"),
    ({"Content-Length": "+5"}, 400, "bad Content-Length"),
    ({"Content-Length": "1_0"}, 400, "bad Content-Length"),  # int() accepts "1_0"
    ({"Content-Length": " 0x10"}, 400, "bad Content-Length"),
    ({"Transfer-Encoding": "chunked"}, 411, "chunked"),
    ({"Content-Length": str(10 ** 30)}, 400, "bad Content-Length"),
    ({"Content-Length": str(9 << 20)}, 413, "exceeds the limit"),
])
def test_bad_content_lengths_are_json_errors(served, headers, status, match):
    port, _ = served
    got, body, _ = send_raw(port, raw_request("POST", "/detect", {"Content-Type": "image/png", **headers}, b"0123456789"))
    assert got == status and match in body["error"], body


def test_two_different_content_lengths_are_refused(served):
    port, _ = served
    data = b"POST /detect HTTP/1.1\r\nContent-Type: image/png\r\nContent-Length: 5\r\nContent-Length: 7\r\n\r\n1234567"
    status, body, _ = send_raw(port, data)
    assert status == 400 and "bad Content-Length" in body["error"]


def test_short_body_is_400_not_a_hang(served):
    port, _ = served
    data = raw_request("POST", "/detect", {"Content-Type": "image/png", "Content-Length": "100"}, b"x" * 10)
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(data)
        s.shutdown(socket.SHUT_WR)
        answer = b"".join(iter(lambda: s.recv(4096), b""))  # until the server closes
    assert answer.startswith(b"HTTP/1.1 400") and b"ended after 10 of 100 bytes" in answer


# -------------------------------------------------------------------------------------- decoding bombs


def test_png_declaring_20000x20000_is_refused_before_decoding(served, imdecode_calls):
    """Old server: cv2.imdecode ran first (a 1.2 MB PNG -> 1.2 GB), the pixel limit was checked after."""
    port, _ = served
    status, body, _ = post(port, header_only_png(20000, 20000), "image/png")
    assert status == 400 and "declares 20000x20000" in body["error"], body
    assert imdecode_calls == []


def test_npz_bomb_is_refused_from_its_npy_header(served, monkeypatch):
    """A 200 MB zero array deflated to ~200 KB: refused from the .npy header, no array data inflated."""
    from clon.runtime import safe_decode

    inflated = []
    monkeypatch.setattr(safe_decode, "read_member", lambda *a: inflated.append(a) or pytest.fail("inflated"))
    port, _ = served
    bomb = npz_bomb()
    assert len(bomb) < 1 << 20
    status, body, _ = post(port, bomb)
    assert status == 400 and "declares 8192x8192" in body["error"], body
    assert inflated == []


def test_npz_member_uncompressed_size_is_capped_from_the_zip_directory():
    from clon.runtime.inputs import InputError
    from clon.runtime.safe_decode import open_npz

    with pytest.raises(InputError, match="declares 30128 uncompressed bytes, exceeds the limit of 1000"):
        open_npz(npz_bomb((100, 100, 3)), "request npz", ("rgb",), max_member_bytes=1000)


def test_npz_with_object_dtype_is_refused(served):
    port, _ = served
    status, body, _ = post(port, object_npz())
    assert status == 400 and "dtype object" in body["error"], body


@pytest.mark.parametrize("arrays,match", [
    ({"rgb": np.zeros((40, 40, 3), np.float64)}, "expected dtype uint8"),
    ({"rgb": np.zeros((40, 40, 3), np.uint8), "extra": np.zeros(3)}, "not allowed"),
    ({"rgb": np.zeros((40, 40, 3), np.uint8), "depth_mm": np.zeros((40, 41), np.float32)}, "declares shape"),
    ({"rgb": np.zeros((40, 40, 3), np.uint8), "K": np.zeros((40, 40))}, "expected 3x3"),
    ({"rgb": np.zeros((40, 40, 9), np.uint8)}, "expected [H,W,3]"),
    ({"rgb": np.zeros(4, dtype=[("a", "u1"), ("b", "f4")])}, "structured"),
])
def test_npz_arrays_are_checked_from_their_headers(served, arrays, match):
    port, _ = served
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    status, body, _ = post(port, buf.getvalue())
    assert status == 400 and match in body["error"], body


def test_npz_lzma_member_and_huge_directory_are_refused(served):
    port, _ = served
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_LZMA) as zf:
        with zf.open("rgb.npy", "w") as fp:
            np.save(fp, np.zeros((40, 40, 3), np.uint8))
    status, body, _ = post(port, buf.getvalue())
    assert status == 400 and "compression method" in body["error"]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k in range(3000):
            zf.writestr(f"m{k}.npy", b"")
    status, body, _ = post(port, buf.getvalue())
    assert status == 400 and "directory is larger" in body["error"]


def test_decoding_is_bounded_to_the_decode_slots(served, monkeypatch):
    """Old server: every concurrent request decoded its frame at once (4 bombs: 7.8-9.3 GB)."""
    from clon.runtime import server as srv

    active, peak, mutex = [0], [0], threading.Lock()
    real = srv.parse_npz

    def slow_parse(body, max_pixels):
        with mutex:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.15)
        try:
            return real(body, max_pixels)
        finally:
            with mutex:
                active[0] -= 1

    monkeypatch.setattr(srv, "parse_npz", slow_parse)
    port, _ = served
    body = good_npz()
    results = []
    threads = [threading.Thread(target=lambda: results.append(post(port, body)[0])) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [200] * 6 and peak[0] == 2


# -------------------------------------------------------------------------------------- slow clients


def test_slow_client_times_out_and_health_still_answers(served):
    """Old server: no timeout; a client trickling its headers held its connection forever."""
    port, lines = served
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"POST /detect HTTP/1.1\r\nContent-Le")
        t0 = time.monotonic()
        assert health(port) == 200  # served meanwhile
        time.sleep(0.3)
        s.sendall(b"n")  # one byte now and then: a per-recv timeout alone would never fire
        closed = s.recv(4096)
        waited = time.monotonic() - t0
    assert waited < REQUEST_TIMEOUT + 1.5
    assert closed.startswith(b"HTTP/1.1 408") and b"request head not received within" in closed, closed
    assert health(port) == 200


def test_slow_headers_on_a_keep_alive_connection_time_out(served):
    """The second request's head is read by the worker: its deadline runs from that request's first byte."""
    port, lines = served
    import http.client

    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(raw_request("GET", "/health", {}))
        r = http.client.HTTPResponse(s, method="GET")
        r.begin()
        assert r.status == 200 and json.loads(r.read())["status"] == "ok"
        s.sendall(b"GET /health HTTP/1.1\r\nHo")
        t0 = time.monotonic()
        answer = s.recv(4096)
    assert time.monotonic() - t0 < REQUEST_TIMEOUT + 1.5
    assert answer.startswith(b"HTTP/1.1 408") or answer == b"", answer
    assert any("too slow or idle" in line for line in lines)


def test_idle_keep_alive_connection_is_closed(served):
    port, _ = served
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        t0 = time.monotonic()
        assert s.recv(16) == b""
        assert time.monotonic() - t0 < REQUEST_TIMEOUT + 1.5


def test_slow_body_gets_408_json(served):
    port, _ = served
    t0 = time.monotonic()
    status, body, _ = send_raw(port, raw_request("POST", "/detect", {"Content-Type": "image/png", "Content-Length": "1000"}, b"\x89PNG"), timeout=5)
    assert status == 408 and "not received within" in body["error"], body
    assert time.monotonic() - t0 < REQUEST_TIMEOUT + 1.5


def test_client_disconnect_is_one_log_line(served, capfd):
    port, lines = served
    before = len(lines)
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(raw_request("POST", "/detect", {"Content-Type": "image/png", "Content-Length": "1000"}, b"\x89PNG"))
    time.sleep(0.1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # close -> RST
    s.close()
    time.sleep(0.3)
    new = [line for line in lines[before:] if "disconnected" in line]
    assert len(new) == 1 and "ConnectionResetError" in new[0]
    assert "Traceback" not in capfd.readouterr().err
    assert health(port) == 200


# -------------------------------------------------------------------------------------- one hostile peer
# Every client here is 127.0.0.1, the hostile one included: a prompt client must be served anyway.


@contextlib.contextmanager
def serving(detector, **limits):
    """A server with its own ``ServerLimits`` (port, log lines); shut down on exit."""
    from clon.runtime.server import ServerLimits, make_server

    lines: list[str] = []
    server = make_server(detector, "127.0.0.1", 0, limits=ServerLimits(**limits), log=lines.append)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield server.server_address[1], lines
    finally:
        server.shutdown()
        server.server_close()


class BlockingDetector:
    """The toy detector, held in its call until ``gate`` is set (a request doing real work)."""

    def __init__(self, det):
        self.det, self.gate, self.calls = det, threading.Event(), 0

    def __getattr__(self, name):
        return getattr(self.det, name)

    def __call__(self, *args, **kwargs):
        self.calls += 1
        self.gate.wait(10)
        return self.det(*args, **kwargs)


def timed_post(port, body, timeout=10.0):
    t0 = time.monotonic()
    status = post_with_timeout(port, body, timeout)
    return status, time.monotonic() - t0


def post_with_timeout(port, body, timeout):
    return send_raw(port, raw_request("POST", "/detect", {"Content-Type": "application/x-npz", "Content-Length": str(len(body))}, body), timeout=timeout)[0]


def test_idle_connections_past_the_cap_leave_a_prompt_client_served(detector):
    """Old server: each idle socket held one of max_connections threads; the rest got 503 at once."""
    with serving(detector, max_connections=4, request_timeout=5.0, first_byte_timeout=5.0) as (port, _):
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(20)]
        time.sleep(0.2)
        try:
            assert [timed_post(port, good_npz())[0] for _ in range(3)] == [200] * 3
        finally:
            for s in idle:
                s.close()


def test_slowloris_heads_past_the_cap_leave_a_prompt_client_served(detector):
    """A request head trickling in stays in the lobby (no worker); old server: 503 to the good client."""
    with serving(detector, max_connections=4, request_timeout=5.0) as (port, _):
        slow = [socket.create_connection(("127.0.0.1", port)) for _ in range(20)]
        for s in slow:
            s.sendall(b"POST /detect HTTP/1.1\r\nContent-Le")
        time.sleep(0.3)
        try:
            assert [timed_post(port, good_npz())[0] for _ in range(3)] == [200] * 3
        finally:
            for s in slow:
                s.close()


def test_first_byte_deadline_closes_a_silent_connection(detector):
    with serving(detector, first_byte_timeout=0.3, request_timeout=5.0) as (port, _):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            t0 = time.monotonic()
            assert s.recv(16) == b""
            assert 0.25 < time.monotonic() - t0 < 1.5


def test_a_prompt_client_displaces_an_idle_keep_alive_connection_when_full(detector):
    """Both workers hold keep-alive connections between requests; a newcomer takes the longest idle."""
    import http.client

    with serving(detector, max_connections=2, request_timeout=5.0, first_byte_timeout=5.0) as (port, lines):
        kept = []
        for _ in range(2):
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(raw_request("GET", "/health", {}))
            r = http.client.HTTPResponse(s, method="GET")
            r.begin()
            assert r.status == 200 and json.loads(r.read())["status"] == "ok"
            kept.append(s)
        time.sleep(0.1)
        try:
            assert timed_post(port, good_npz())[0] == 200
            assert kept[0].recv(16) == b""  # the first (longest idle) was closed for it
            assert any("idle connection closed" in line for line in lines), lines[-3:]
        finally:
            for s in kept:
                s.close()


def test_cap_answers_503_json_only_when_every_worker_does_real_work(detector):
    blocking = BlockingDetector(detector)
    with serving(blocking, max_connections=2, admission_timeout=0.5) as (port, _):
        busy = [threading.Thread(target=post_with_timeout, args=(port, good_npz(), 15)) for _ in range(2)]
        for t in busy:
            t.start()
        deadline = time.monotonic() + 5
        while blocking.calls < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)  # the second request is queued behind the detection lock
        t0 = time.monotonic()
        status, body, headers = send_raw(port, raw_request("GET", "/health", {}), method="GET")
        waited = time.monotonic() - t0
        blocking.gate.set()
        for t in busy:
            t.join()
        assert status == 503 and "every connection is in use" in body["error"] and headers["Retry-After"] == "1"
        assert 0.4 < waited < 2.0  # it waited admission_timeout for a worker first
        assert health(port) == 200


def test_declared_but_unsent_bodies_hold_no_budget(detector):
    """Old server: each body reserved its Content-Length before a byte arrived, so two declared 8 MiB
    bodies sent at 1 byte/s took the whole 16 MiB budget and the good request waited for them."""
    with serving(detector, max_body_bytes=8 << 20, body_budget_bytes=16 << 20, request_timeout=5.0) as (port, _):
        slow = [socket.create_connection(("127.0.0.1", port)) for _ in range(3)]
        for s in slow:
            s.sendall(raw_request("POST", "/detect", {"Content-Type": "image/png", "Content-Length": str(8 << 20)}, b"\x89"))
        time.sleep(0.3)
        try:
            for _ in range(3):
                status, took = timed_post(port, good_npz(), timeout=10)
                assert status == 200 and took < 2.0, (status, took)
        finally:
            for s in slow:
                s.close()


def test_full_budget_drops_the_slowest_body_for_a_faster_one(detector):
    """A body that stalls after 300 KiB holds most of a 384 KiB budget; a prompt 230 KB request gets
    the budget at once (the stalled one gets a 503) instead of waiting out its deadline."""
    body = good_npz()
    with serving(detector, max_body_bytes=384 << 10, body_budget_bytes=384 << 10, request_timeout=5.0) as (port, lines):
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(raw_request("POST", "/detect", {"Content-Type": "image/png", "Content-Length": str(380 << 10)}, bytes(300 << 10)))
            time.sleep(0.5)
            status, took = timed_post(port, body, timeout=10)
            answer = s.recv(4096)
        assert status == 200 and took < 2.0, (status, took)
        assert answer.startswith(b"HTTP/1.1 503") and b"body budget is full" in answer, answer


def test_displaceable_order_address_then_phase():
    from clon.runtime.server import BODY, BUSY, HEADERS, IDLE, Conn, displaceable

    now = 100.0
    a = [Conn(None, "10.0.0.1", IDLE, since=now - 1), Conn(None, "10.0.0.1", BUSY, since=now - 50)]
    b = [Conn(None, "10.0.0.2", BODY, since=now - 5, received=5),  # 1 B/s: slow
         Conn(None, "10.0.0.2", HEADERS, since=now - 3),  # stalled head
         Conn(None, "10.0.0.2", IDLE, since=now - 2), Conn(None, "10.0.0.2", IDLE, since=now - 9),
         Conn(None, "10.0.0.2", HEADERS, since=now - 0.05),  # just started: never
         Conn(None, "10.0.0.2", BODY, since=now - 5, received=50 << 20)]  # 10 MiB/s: never
    got = displaceable(a + b, now, min_rate=1 << 20)
    assert got == [b[3], b[2], b[1], b[0], a[0]]  # the address holding more goes first; busy never


def test_budget_victim_only_a_slower_body():
    from clon.runtime.server import BODY, BUSY, Conn, budget_victim

    now = 10.0
    me = Conn(None, "a", BODY, since=now - 1, received=1 << 20, held=1 << 20)
    slow = Conn(None, "a", BODY, since=now - 8, received=800, held=800)
    fast = Conn(None, "b", BODY, since=now - 1, received=8 << 20, held=8 << 20)
    done = Conn(None, "c", BUSY, since=now - 9, received=0, held=4 << 20)
    fresh = Conn(None, "d", BODY, since=now - 0.01, received=0, held=64 << 10)  # presumed prompt
    min_rate = 1 << 20
    assert budget_victim([me, slow, fast, done, fresh], me, now, min_rate) is slow
    assert budget_victim([me, fast, done, fresh], me, now, min_rate) is None  # none under min_rate
    assert budget_victim([slow, fast], fast, now, min_rate) is slow
    assert budget_victim([slow, fresh], fresh, now, min_rate) is slow
    assert budget_victim([slow, me], slow, now, min_rate) is None  # never a faster one


@pytest.mark.parametrize("field,value", [("max_connections", 0), ("max_body_bytes", -1), ("request_timeout", float("nan")),
                                         ("first_byte_timeout", 0), ("body_min_rate", float("inf")), ("max_waiting", 1.5),
                                         ("admission_timeout", -1.0), ("decode_slots", True)])
def test_server_limits_are_checked(field, value):
    from clon.errors import ClonError
    from clon.runtime.server import ServerLimits

    with pytest.raises(ClonError, match=f"server limit {field}: expected"):
        ServerLimits(**{field: value})


def test_lobby_overflow_closes_the_oldest_waiting_first(detector):
    with serving(detector, max_waiting=4, first_byte_timeout=5.0, request_timeout=5.0) as (port, _):
        socks = []
        for _ in range(8):
            socks.append(socket.create_connection(("127.0.0.1", port), timeout=3))
            time.sleep(0.05)
        try:
            time.sleep(0.2)
            assert all(s.recv(16) == b"" for s in socks[:4])  # closed to keep 4 waiting
            socks[-1].setblocking(False)
            with pytest.raises(BlockingIOError):  # still open, still waiting
                socks[-1].recv(16)
            assert health(port) == 200
        finally:
            for s in socks:
                s.close()


# -------------------------------------------------------------------------------------- methods


@pytest.mark.parametrize("method,path,allow", [
    ("PUT", "/detect", "POST"), ("DELETE", "/detect", "POST"), ("PATCH", "/detect", "POST"), ("OPTIONS", "/detect", "POST"),
    ("GET", "/detect", "POST"), ("POST", "/health", "GET"), ("PUT", "/health", "GET"), ("TRACE", "/health", "GET"),
    ("BREW", "/health", "GET"),
])
def test_wrong_method_is_json_405_with_allow(served, method, path, allow):
    """Old server: the stdlib's HTML 501 page for PUT/DELETE/PATCH/OPTIONS."""
    port, _ = served
    status, body, headers = send_raw(port, raw_request(method, path, {"Content-Length": "0"}), method=method)
    assert status == 405 and headers["Allow"] == allow and headers["Content-Type"] == "application/json"
    assert body["status"] == 405 and allow in body["error"]


def test_head_is_405_without_a_body(served):
    port, _ = served
    status, body, headers = send_raw(port, raw_request("HEAD", "/health", {}), method="HEAD")
    assert status == 405 and headers["Allow"] == "GET" and headers["Content-Type"] == "application/json" and body == {}


@pytest.mark.parametrize("line", [b"GARBAGE\r\n", b"GET /health HTTP/x.y\r\n", b"GET /" + b"a" * 70000 + b" HTTP/1.1\r\n"])
def test_stdlib_parse_errors_are_json(served, line):
    port, _ = served
    status, body, headers = send_raw(port, line + b"\r\n")
    assert 400 <= status < 500 and headers["Content-Type"] == "application/json" and "error" in body


# -------------------------------------------------------------------------------------- fuzz

METHODS = st.sampled_from(["GET", "POST", "PUT", "DELETE", "PATCH", "HEAD", "OPTIONS", "CONNECT", "TRACE", "post"]) | st.text("ABCXYZ_", min_size=1, max_size=8)
PATHS = st.sampled_from(["/detect", "/health", "/", "//detect", "/detect?masks=1", "/detect?masks=%ff&masks", "*"]) | st.text(
    st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=30)
HEADER_NAMES = st.sampled_from(["Content-Length", "Content-Type", "Transfer-Encoding", "Connection", "Expect", "Host"]) | st.text(
    st.characters(min_codepoint=33, max_codepoint=126, blacklist_characters=":"), min_size=1, max_size=12)
HEADER_VALUES = st.sampled_from(["-1", "0", "5", "99999999999999", "chunked", "image/png", "application/x-npz", "close", "100-continue"]) | st.text(
    st.characters(min_codepoint=32, max_codepoint=126), max_size=20)
BODIES = st.binary(max_size=512) | st.sampled_from([good_npz()[:300], object_npz(), b"\x89PNG\r\n\x1a\n" + bytes(40)])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(method=METHODS, path=PATHS, headers=st.lists(st.tuples(HEADER_NAMES, HEADER_VALUES), max_size=6),
       body=BODIES, version=st.sampled_from(["HTTP/1.1", "HTTP/1.0"]))
def test_fuzz_every_answer_is_json_4xx_or_200(served, method, path, headers, body, version):
    port, _ = served
    head = f"{method} {path} {version}\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers) + "\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        try:
            s.sendall(head.encode("latin-1") + body)
            s.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        import http.client

        r = http.client.HTTPResponse(s, method=method)
        r.begin()
        raw = r.read()
    assert r.status == 200 or 400 <= r.status < 500, (r.status, raw[:200])
    assert r.getheader("Content-Type") == "application/json"
    if method != "HEAD":
        obj = json.loads(raw)
        assert r.status == 200 or obj["status"] == r.status
    assert health(port) == 200
