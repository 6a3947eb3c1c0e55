"""Load test of ``clon serve`` under hostile traffic: concurrent clients, hostile bodies interleaved with
good requests; reports requests answered, good-request latency (p50/p95) and the server's peak RSS.

The server runs in its own process (a toy bundle + a fixed proposal source, no model weights) so its
memory is measured alone, from ``/proc/<pid>/status`` (VmHWM = peak resident set, VmRSS = now):

    python -m clon.benchmarks.latency.server_load --clients 20 --rounds 10      # the large figure
    python -m clon.benchmarks.latency.server_load serve --bundle B --port-file F  # (the server process)

Hostile bodies (``hostile_requests``): Content-Length -1 with a stream behind it, a chunked body, a
PNG declaring 8192 x 8192 (~100 KB on the wire), an npz holding a 200 MB zero array (~200 KB), an npz
with an object array, a truncated body, an oversized Content-Length, garbage, and wrong methods.

Availability under one hostile peer (``availability``): paced good clients beside an attacker in its
own process, on a server with ``clon serve``'s default limits; each attack mode next to the no-attack
baseline, in one invocation (the figures of ``benchmarks/results/server_load/``):

    python -m clon.benchmarks.latency.server_load availability --out benchmarks/results/server_load

Attack modes (``ATTACKS``): ``idle`` 80 connections that never send a byte, each reopened as soon as
the server closes it; ``slow-body`` 3 POSTs declaring a 64 MiB body and sending 1 byte/s;
``slow-headers`` 80 request lines followed by 1 header byte/s; reopened likewise. Traffic to
127.0.0.1 only, bounded in connections per second and in time.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import http.client
import io
import json
import math
import os
import selectors
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np

from clon.artifacts.object_set import Templates
from clon.benchmarks.latency.machine import machine_info
from clon.export.toy_bundle import toy_bundle
from clon.fileio import check_output_dir, write_json_atomic, write_text_atomic
from clon.runtime.client import DetectionClient
from clon.runtime.descriptors import mask_boxes
from clon.runtime.detector import Detector, DetectorConfig
from clon.runtime.proposals import Proposals

REQUEST_IMAGE_HW = (240, 320)
BOMB_SIDE = 8192  # 67 MP > the default 50 MP limit; decoded: 67 MB gray (201 MB as RGB)


# ---------------------------------------------------------------------------------------- toy server


def toy_proposals(rgb: np.ndarray):
    """Two fixed box proposals scaled to the image (stands in for SAM 3)."""
    h, w = rgb.shape[:2]
    masks = np.zeros((2, h, w), bool)
    masks[0, h // 4:h // 2, w // 4:w // 2] = True
    masks[1, h // 2:3 * h // 4, w // 2:3 * w // 4] = True
    return Proposals(masks, mask_boxes(masks), np.array([0.9, 0.8], np.float32), np.array([1, 2], np.int32))


def toy_server_bundle(out: str | os.PathLike) -> Path:
    """A two-object toy bundle from synthetic templates (coloured squares); needs onnx (build side)."""
    out = Path(out)
    K = np.array([[200.0, 0, 64], [0, 200.0, 64], [0, 0, 1]])
    templates = []
    for colour in ((230, 200, 20), (240, 240, 240)):
        rgb = np.zeros((4, 128, 128, 3), np.uint8)
        mask = np.zeros((4, 128, 128), bool)
        for v in range(4):
            mask[v, 32 + 4 * v:96, 32:96 - 4 * v] = True
        rgb[mask] = colour
        templates.append(Templates(rgb=rgb, depth_mm=np.where(mask, 400.0, 0).astype(np.float32), mask=mask,
                                   R=np.tile(np.eye(3), (4, 1, 1)), t_mm=np.tile([0, 0, 400.0], (4, 1)), K=K))
    points = np.random.default_rng(0).uniform(-25, 25, (2, 64, 3)).astype(np.float32)
    return toy_bundle(out, templates, ["duck", "cube"], [1, 2], points, work_dir=out.parent)


def hostile_body_limits(request_timeout: float = 10.0) -> dict:
    """Limits of the hostile-body load (``run_load``): small bodies, room for every client at once."""
    return {"max_body_bytes": 8 << 20, "body_budget_bytes": 32 << 20, "decode_slots": 2,
            "request_timeout": request_timeout, "max_connections": 128}


def load_server_module(path: str | None):
    """``clon.runtime.server``, or another revision's ``server.py`` (to measure before/after)."""
    if not path:
        from clon.runtime import server
        return server
    import importlib.util

    spec = importlib.util.spec_from_file_location("clon_server_under_test", path)
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # dataclasses look it up
    spec.loader.exec_module(module)
    return module


def serve(bundle: str, port_file: str, limits: dict, server_module: str | None = None) -> None:
    """Server process: toy detector on 127.0.0.1, any free port (written to ``port_file``); ``limits``
    are ``ServerLimits`` fields (those the server module knows; the rest are its defaults)."""
    srv = load_server_module(server_module)
    det = Detector.from_bundle(bundle, DetectorConfig(tau_match=0.0), proposal_source=toy_proposals)
    known = {f.name for f in dataclasses.fields(srv.ServerLimits)}
    limits = srv.ServerLimits(**{k: v for k, v in limits.items() if k in known})
    server = srv.make_server(det, "127.0.0.1", 0, limits=limits, log=lambda m: None if '"' in m else print(m, file=sys.stderr, flush=True))
    Path(port_file + ".tmp").write_text(str(server.server_address[1]))
    os.replace(port_file + ".tmp", port_file)
    server.serve_forever()


class ServerProcess:
    """``serve`` in a subprocess; ``vm()`` reads its /proc status (kB). ``limits``: ``ServerLimits``
    fields (default: ``hostile_body_limits(request_timeout)``; ``{}``: ``clon serve``'s defaults)."""

    def __init__(self, bundle: str | os.PathLike, request_timeout: float = 10.0, start_timeout: float = 60.0,
                 limits: dict | None = None, server_module: str | None = None):
        self.port_file = tempfile.mktemp(prefix="clon-serve-port-")
        limits = hostile_body_limits(request_timeout) if limits is None else limits
        cmd = [sys.executable, "-m", "clon.benchmarks.latency.server_load", "serve", "--bundle", str(bundle),
               "--port-file", self.port_file, "--limits", json.dumps(limits)]
        if server_module:
            cmd += ["--server-module", str(server_module)]
        self.log = tempfile.NamedTemporaryFile(prefix="clon-serve-log-", suffix=".txt", delete=False)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self.log)
        deadline = time.monotonic() + start_timeout
        while not os.path.exists(self.port_file):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.log_tail() if self.proc.poll() is not None else "timeout"
                self.close()
                raise RuntimeError(f"server process did not start: {err}")
            time.sleep(0.05)
        self.port = int(Path(self.port_file).read_text())
        self.url = f"http://127.0.0.1:{self.port}"

    def log_tail(self, n: int = 2000) -> str:
        return Path(self.log.name).read_text(errors="replace")[-n:]

    def vm(self) -> dict[str, int]:
        out = {}
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith(("VmHWM", "VmRSS", "Threads")):
                k, v = line.split(":", 1)
                out[k] = int(v.split()[0])
        return out

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        for f in (self.port_file, self.log.name):
            if os.path.exists(f):
                os.unlink(f)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------- bodies


def good_npz(seed: int = 0) -> bytes:
    rgb = np.random.default_rng(seed).integers(0, 256, (*REQUEST_IMAGE_HW, 3), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, rgb=rgb)
    return buf.getvalue()


@functools.lru_cache(maxsize=None)
def png_bomb(side: int = BOMB_SIDE) -> bytes:
    """A valid gray PNG declaring side x side, all zeros: ~side^2 / 1000 bytes on the wire."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    comp, row, parts = zlib.compressobj(9), bytes(side + 1), []
    for _ in range(side):  # filter byte 0 + side zero samples per row
        parts.append(comp.compress(row))
    parts.append(comp.flush())
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b"")


@functools.lru_cache(maxsize=None)
def npz_bomb(shape: tuple[int, ...] = (BOMB_SIDE, BOMB_SIDE, 3), key: str = "rgb") -> bytes:
    """An npz (what np.savez_compressed writes) of one all-zero uint8 array of ``shape``, deflated."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        with zf.open(key + ".npy", "w", force_zip64=True) as fp:
            np.lib.format.write_array_header_1_0(fp, {"descr": "|u1", "fortran_order": False, "shape": shape})
            left, block = int(np.prod(shape)), bytes(1 << 22)
            while left:
                fp.write(block[:min(left, len(block))])
                left -= min(left, len(block))
    return buf.getvalue()


def object_npz() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, rgb=np.array([{"a": 1}, None], dtype=object))
    return buf.getvalue()


def raw_request(method: str, path: str, headers: dict, body: bytes = b"") -> bytes:
    head = f"{method} {path} HTTP/1.1\r\nHost: x\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n"
    return head.encode("latin-1") + body


def hostile_requests() -> list[tuple[str, bytes]]:
    """(name, raw request bytes): each must get a JSON 4xx and cost the server no decoded frame."""
    npz = {"Content-Type": "application/x-npz"}
    png = {"Content-Type": "image/png"}
    pb, nb = png_bomb(), npz_bomb()
    return [
        ("content-length -1", raw_request("POST", "/detect", {**npz, "Content-Length": "-1"}, bytes(256 << 10))),
        ("chunked", raw_request("POST", "/detect", {**npz, "Transfer-Encoding": "chunked"}, b"10000\r\n" + bytes(1 << 16))),
        ("png bomb", raw_request("POST", "/detect", {**png, "Content-Length": str(len(pb))}, pb)),
        ("npz bomb", raw_request("POST", "/detect", {**npz, "Content-Length": str(len(nb))}, nb)),
        ("npz object", raw_request("POST", "/detect", {**npz, "Content-Length": str(len(object_npz()))}, object_npz())),
        ("oversized length", raw_request("POST", "/detect", {**npz, "Content-Length": str(10 ** 12)})),
        ("garbage png", raw_request("POST", "/detect", {**png, "Content-Length": "7"}, b"garbage")),
        ("put", raw_request("PUT", "/detect", {"Content-Length": "3"}, b"abc")),
        ("delete", raw_request("DELETE", "/health", {})),
    ]


def send_raw(port: int, data: bytes, timeout: float = 30.0, method: str = "POST") -> tuple[int, dict, dict]:
    """Send raw bytes, read one answer: (status, JSON body ({} when none), headers). Status 0: no answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        try:
            s.sendall(data)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered early and closed; read what it said
        r = http.client.HTTPResponse(s, method=method)
        try:
            r.begin()
            raw = r.read()
        except (http.client.HTTPException, OSError) as exc:
            return 0, {"exception": f"{type(exc).__name__}: {exc}"}, {}
        return r.status, json.loads(raw) if raw else {}, dict(r.getheaders())


# ---------------------------------------------------------------------------------------- load


def run_load(server: ServerProcess, clients: int = 8, rounds: int = 4, good_per_hostile: int = 2) -> dict:
    """Each client, ``rounds`` times: every hostile request (in a rotated order), each followed by
    ``good_per_hostile`` good npz requests (``DetectionClient``); all of them concurrently."""
    body = good_npz()
    base = server.vm()
    hostile = hostile_requests()
    lat, good_status, bad_status, errors = [], [], {}, []
    mutex = threading.Lock()

    def client(k: int) -> None:
        dc = DetectionClient(server.url, timeout=60)
        for r in range(rounds):
            for name, data in hostile[(k + r) % len(hostile):] + hostile[:(k + r) % len(hostile)]:
                status, obj, _ = send_raw(server.port, data, method=data.split(b" ", 1)[0].decode())
                with mutex:
                    bad_status.setdefault(name, []).append(status)
                    if not (400 <= status < 500 and "error" in obj):
                        errors.append(f"{name}: {status} {obj}")
                for _ in range(good_per_hostile):
                    t0 = time.perf_counter()
                    try:
                        dc._request("/detect", body, "application/x-npz")
                        ok = 200
                    except Exception as exc:  # noqa: BLE001 - counted, reported
                        ok = str(exc)
                    with mutex:
                        lat.append(time.perf_counter() - t0)
                        good_status.append(ok)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    peak = server.vm()
    health = DetectionClient(server.url, timeout=10).health()["status"]
    lat_ms = np.asarray(lat) * 1000
    return {
        "clients": clients,
        "requests": len(good_status) + sum(len(v) for v in bad_status.values()),
        "good_requests": len(good_status),
        "good_ok": sum(s == 200 for s in good_status),
        "hostile_requests": sum(len(v) for v in bad_status.values()),
        "hostile_answered_4xx_json": sum(len(v) for v in bad_status.values()) - len(errors),
        "hostile_status": {k: sorted(set(v)) for k, v in bad_status.items()},
        "errors": errors[:10] + [s for s in good_status if s != 200][:10],
        "good_latency_ms_p50": float(np.percentile(lat_ms, 50)),
        "good_latency_ms_p95": float(np.percentile(lat_ms, 95)),
        "wall_s": wall,
        "rss_baseline_mb": base["VmRSS"] / 1024,
        "peak_rss_mb": peak["VmHWM"] / 1024,
        "peak_rss_growth_mb": (peak["VmHWM"] - base["VmHWM"]) / 1024,
        "health_after": health,
        "server_log_tail": server.log_tail(600).splitlines()[-5:],
    }


# ---------------------------------------------------------------------------------------- availability

# mode -> (connections held at once, what each sends): the attacks on a server's availability measured
# against ``clon serve`` (the 64 MiB body is its default ``max_body_bytes``).
ATTACKS = {
    "none": (0, ""),
    "idle": (80, "nothing: connects and waits"),
    "slow-body": (3, "POST /detect declaring Content-Length 64 MiB, then 1 byte/s"),
    "slow-headers": (80, "a request line, then 1 header byte/s"),
}
SLOW_BODY_DECLARED = 64 << 20
ATTACK_MAX_CONNECTS_PER_S = 500  # the attacker's reconnect rate is bounded: a connect flood is not the point
GOOD_TIMEOUT_S = 10.0  # a good request unanswered by then counts as failed
GOAL_SUCCESS, GOAL_P95_RATIO = 0.95, 2.0
ATTACK_LEAD_S = 1.0  # the attacker's connections are open this long before the good clients start


def attack(mode: str, port: int, seconds: float) -> dict:
    """The hostile peer (run in its own process: its CPU and GIL are not the good clients'). Holds
    ``ATTACKS[mode][0]`` connections to 127.0.0.1:``port`` for ``seconds``; one the server closes or
    answers is reopened at once (at most ``ATTACK_MAX_CONNECTS_PER_S``). Returns its counts."""
    n = ATTACKS[mode][0]
    first, trickle = {"slow-body": (raw_request("POST", "/detect", {"Content-Type": "image/png", "Content-Length": str(SLOW_BODY_DECLARED)}), b"\x89"),
                      "slow-headers": (b"POST /detect HTTP/1.1\r\n", b"X")}.get(mode, (b"", b""))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # stop, close, report
    sel = selectors.DefaultSelector()
    counts = {"connects": 0, "closed_by_server": 0, "answers": {}, "connect_errors": 0, "trickled_bytes": 0}
    end = time.monotonic() + seconds
    window = [time.monotonic(), 0]  # start of the current second, connects in it

    def open_one() -> bool:
        now = time.monotonic()
        if now - window[0] >= 1.0:
            window[:] = [now, 0]
        if window[1] >= ATTACK_MAX_CONNECTS_PER_S:
            return False
        window[1] += 1
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=2)
            if first:
                s.sendall(first)
        except OSError:
            counts["connect_errors"] += 1
            return False
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        counts["connects"] += 1
        return True

    def close_one(s: socket.socket) -> None:
        sel.unregister(s)
        s.close()

    missing, next_byte = n, time.monotonic() + 1.0
    print("ready", flush=True)
    while time.monotonic() < end and not stop.is_set():
        while missing and open_one():
            missing -= 1
        for key, _ in sel.select(timeout=0.05):
            try:
                data = key.fileobj.recv(4096)
            except OSError:
                data = b""
            if data.startswith(b"HTTP/1.1 "):
                code = data[9:12].decode("latin-1")
                counts["answers"][code] = counts["answers"].get(code, 0) + 1
            counts["closed_by_server"] += 1
            close_one(key.fileobj)
            missing += 1
        if trickle and time.monotonic() >= next_byte:
            next_byte += 1.0
            for key in list(sel.get_map().values()):
                try:
                    key.fileobj.send(trickle)
                    counts["trickled_bytes"] += 1
                except OSError:
                    counts["closed_by_server"] += 1
                    close_one(key.fileobj)
                    missing += 1
    for key in list(sel.get_map().values()):
        close_one(key.fileobj)
    return counts


def good_client(url: str, body: bytes, seconds: float, interval: float, offset: float,
                timeout: float = GOOD_TIMEOUT_S) -> list[tuple[float, str]]:
    """A prompt client with a frame every ``interval`` s for ``seconds`` (a camera loop): one
    ``DetectionClient`` request per slot; a slot that passed while the previous request was still
    waiting is a missed frame, counted as failed. Returns (latency s, "200" or why not) per slot."""
    dc = DetectionClient(url, timeout=timeout)
    out, start = [], time.monotonic() + offset
    for i in range(int(round(seconds / interval))):
        slot = start + i * interval
        if time.monotonic() > slot + interval:
            out.append((math.nan, "missed: the previous request was still waiting"))
            continue
        time.sleep(max(0.0, slot - time.monotonic()))
        t0 = time.perf_counter()
        try:
            dc._request("/detect", body, "application/x-npz")
            result = "200"
        except Exception as exc:  # noqa: BLE001 - counted, reported
            result = str(exc)[-160:]
        out.append((time.perf_counter() - t0, result))
    return out


def run_attack(server: ServerProcess, mode: str, seconds: float = 20.0, clients: int = 4, interval: float = 0.5,
               timeout: float = GOOD_TIMEOUT_S) -> dict:
    """Good clients for ``seconds`` while the ``mode`` attacker runs in its own process (until the last
    good request ends): good requests answered (200) within ``timeout`` and their latency (p50/p95)."""
    attacker = None
    if ATTACKS[mode][0]:
        cmd = [sys.executable, "-m", "clon.benchmarks.latency.server_load", "attack", "--mode", mode,
               "--port", str(server.port), "--seconds", str(seconds + ATTACK_LEAD_S + timeout + 5)]
        attacker = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        if attacker.stdout.readline().strip() != "ready":
            attacker.kill()
            attacker.wait()
            raise RuntimeError(f"attacker {mode} did not start")
        time.sleep(ATTACK_LEAD_S)  # its connections are open before the first good request
    body = good_npz()
    results: list[tuple[float, str]] = []
    mutex = threading.Lock()

    def one(k: int) -> None:
        got = good_client(server.url, body, seconds, interval, offset=k * interval / clients, timeout=timeout)
        with mutex:
            results.extend(got)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    out = summarise_run(mode, results, clients, interval, seconds, wall)
    if attacker is not None:
        try:
            attacker.terminate()  # it closes its connections and reports
            text, _ = attacker.communicate(timeout=10)
            out["attacker_counts"] = json.loads(text.strip().splitlines()[-1])
        except (subprocess.TimeoutExpired, ValueError, IndexError):
            attacker.kill()
            attacker.wait()
    return out


def summarise_run(mode: str, results: list[tuple[float, str]], clients: int, interval: float, seconds: float, wall: float) -> dict:
    """Success rate and latency of the answered requests; the most frequent failures."""
    ok = [lat for lat, r in results if r == "200"]
    failures: dict[str, int] = {}
    for _, r in results:
        if r != "200":
            failures[r] = failures.get(r, 0) + 1
    ms = np.asarray(ok) * 1000
    n, what = ATTACKS[mode]
    return {
        "mode": mode, "attacker": f"{n} connections; each sends {what}" if n else "",
        "good_clients": clients, "interval_s": interval, "seconds": seconds, "wall_s": round(wall, 2),
        "good_requests": len(results), "good_ok": len(ok), "success_rate": len(ok) / max(1, len(results)),
        "p50_ms": float(np.percentile(ms, 50)) if ok else None, "p95_ms": float(np.percentile(ms, 95)) if ok else None,
        "max_ms": float(np.max(ms)) if ok else None,
        "failures": dict(sorted(failures.items(), key=lambda kv: -kv[1])[:5]),
    }


def availability(bundle: str | os.PathLike, modes=tuple(ATTACKS), seconds: float = 15.0, clients: int = 4,
                 interval: float = 0.5, server_module: str | None = None) -> dict:
    """Every mode on one server process with ``clon serve``'s default limits (baseline and attacks share
    the machine's noise); the goal per attack: >= 95 % answered, p95 <= 2x the no-attack p95."""
    with ServerProcess(bundle, limits={}, server_module=server_module) as server:
        run_attack(server, "none", seconds=2.0, clients=1, interval=0.2)  # warm-up: first inference, imports
        runs = [run_attack(server, m, seconds, clients, interval) for m in modes]
        log_tail = server.log_tail(1500).splitlines()[-8:]
    base = next((r for r in runs if r["mode"] == "none"), None)
    for r in runs:
        r["p95_vs_baseline"] = r["p95_ms"] / base["p95_ms"] if base and base["p95_ms"] and r["p95_ms"] is not None else None
        r["goal_met"] = r["success_rate"] >= GOAL_SUCCESS and (base is None or r["p95_vs_baseline"] is not None and r["p95_vs_baseline"] <= GOAL_P95_RATIO)
    return {"server": server_module or "clon.runtime.server", "limits": "ServerLimits() defaults (those of clon serve)",
            "goal": f"each attack: >= {GOAL_SUCCESS:.0%} of good requests answered, p95 <= {GOAL_P95_RATIO:g}x the no-attack p95",
            "machine": machine_info(), "runs": runs, "server_log_tail": log_tail}


def availability_markdown(out: dict) -> str:
    rows = ["| attack | attacker | good requests | answered | success | p50 ms | p95 ms | p95 / baseline | goal |",
            "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in out["runs"]:
        fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731 - None: nothing answered
        rows.append(f"| {r['mode']} | {r['attacker'] or '-'} | {r['good_requests']} | {r['good_ok']} | {r['success_rate']:.1%} | "
                    f"{fmt(r['p50_ms'], '.0f')} | {fmt(r['p95_ms'], '.0f')} | {fmt(r['p95_vs_baseline'], '.2f')} | {'met' if r['goal_met'] else 'MISSED'} |")
    first, m = (out["runs"] or [{}])[0], out["machine"]
    return "\n".join([
        "# `clon serve` availability under one hostile local peer",
        "",
        f"Server: `{out['server']}`, {out['limits']}, toy bundle (2 objects, fixed proposals). {first.get('good_clients')}"
        f" good clients, each with a frame every {first.get('interval_s')} s for {first.get('seconds')} s per mode"
        " (one `DetectionClient` request, a 320x240 npz, per frame; a frame that passes while the previous request"
        f" still waits counts as failed, as does an error or no answer within {GOOD_TIMEOUT_S:g} s); the attacker"
        " runs in its own process, all traffic on 127.0.0.1. p50/p95 over the answered requests. Goal: " + out["goal"] + ".",
        "",
        *rows,
        "",
        f"Machine: {m.get('cpu_model', '?')}, {m.get('cpu_affinity') or m.get('cpu_count')} cores, load average"
        f" {', '.join(f'{x:.1f}' for x in m.get('loadavg', []))} at the end (shared: figures are noisy; the baseline and"
        " the attacks ran in one invocation, on one server process).",
        "",
        "Regenerate" + (" (the server module is another revision's `runtime/server.py`, e.g. written by"
                        " `git show REV:runtime/server.py > FILE`):" if out["server"] != "clon.runtime.server" else ":"),
        "",
        f"    {out['command']}",
        "",
    ])


def _main_availability(args) -> int:
    modes = tuple(m.strip() for m in args.modes.split(","))
    bad = [m for m in modes if m not in ATTACKS]
    if bad:
        print(f"clon: error: --modes: unknown attack {bad[0]!r} (expected some of {', '.join(ATTACKS)})", file=sys.stderr)
        return 2
    if not (0 < args.seconds <= 120 and 1 <= args.clients <= 32 and 0.01 <= args.interval <= 10):
        print("clon: error: availability: expected --seconds in (0, 120], --clients 1..32, --interval 0.01..10", file=sys.stderr)
        return 2
    out_dir = check_output_dir(args.out) if args.out else None
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("CLON_CACHE", tmp)
        bundle = toy_server_bundle(Path(tmp) / "toy.clon")
        out = availability(bundle, modes, args.seconds, args.clients, args.interval, args.server_module)
    flags = (("modes", args.modes), ("seconds", args.seconds), ("clients", args.clients), ("interval", args.interval),
             ("server-module", args.server_module), ("out", args.out), ("name", args.name))
    out["command"] = "python -m clon.benchmarks.latency.server_load availability " + " ".join(f"--{k} {v}" for k, v in flags if v is not None)
    print(json.dumps(out["runs"], indent=2))
    if out_dir is not None:
        write_json_atomic(out_dir / f"{args.name}.json", out)
        write_text_atomic(out_dir / f"{args.name}.md", availability_markdown(out))
    return 0 if all(r["goal_met"] for r in out["runs"]) else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    s = sub.add_parser("serve")
    s.add_argument("--bundle", required=True)
    s.add_argument("--port-file", required=True)
    s.add_argument("--limits", default="{}", help="ServerLimits fields as JSON")
    s.add_argument("--server-module", default=None)
    a = sub.add_parser("attack")
    a.add_argument("--mode", choices=sorted(ATTACKS), required=True)
    a.add_argument("--port", type=int, required=True)
    a.add_argument("--seconds", type=float, required=True)
    v = sub.add_parser("availability", help="good clients beside each attack mode, next to the no-attack baseline")
    v.add_argument("--modes", default=",".join(ATTACKS))
    v.add_argument("--seconds", type=float, default=15.0, help="per mode")
    v.add_argument("--clients", type=int, default=4)
    v.add_argument("--interval", type=float, default=0.5, help="s between one good client's requests")
    v.add_argument("--server-module", default=None, help="another revision's runtime/server.py (before/after)")
    v.add_argument("--out", default=None, help="folder for NAME.json + NAME.md")
    v.add_argument("--name", default="availability")
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--good-per-hostile", type=int, default=1)
    args = ap.parse_args(argv)
    if args.cmd == "serve":
        serve(args.bundle, args.port_file, json.loads(args.limits), args.server_module)
        return 0
    if args.cmd == "attack":
        if not (0 < args.seconds <= 600 and 0 < args.port < 65536):
            print("clon: error: attack: expected --seconds in (0, 600] and --port in 1..65535", file=sys.stderr)
            return 2
        print(json.dumps(attack(args.mode, args.port, args.seconds)), flush=True)
        return 0
    if args.cmd == "availability":
        return _main_availability(args)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("CLON_CACHE", tmp)
        bundle = toy_server_bundle(Path(tmp) / "toy.clon")
        with ServerProcess(bundle) as server:
            server_warm = run_load(server, clients=1, rounds=1, good_per_hostile=1)  # warm-up: first inference, imports
            del server_warm
            out = run_load(server, args.clients, args.rounds, args.good_per_hostile)
    print(json.dumps(out, indent=2))
    return 0 if out["good_ok"] == out["good_requests"] and not out["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
