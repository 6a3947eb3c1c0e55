"""Memory of ``clon serve`` under hostile load, and its availability beside one hostile peer, measured
on a server in its own process (``/proc/<pid>/status`` VmHWM = peak resident set). Loopback only,
bounded in count and time."""

from __future__ import annotations

import threading

import pytest

from clon.benchmarks.latency.server_load import ATTACKS, ServerProcess, hostile_requests, raw_request, run_attack, run_load, send_raw, toy_server_bundle

# What a request may add to the server's peak RSS: the good frames are 320 x 240; every hostile body is
# refused from its headers. The pre-hardening server grew by >= 200 MB per bomb (67 MP PNG -> 201 MB RGB,
# npz -> 201 MB array), so one concurrent pair of bombs alone breaks this bound.
PEAK_RSS_GROWTH_MB = 64


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, monkeypatch_module):
    tmp = tmp_path_factory.mktemp("server_load")
    monkeypatch_module.setenv("CLON_CACHE", str(tmp / "cache"))
    return toy_server_bundle(tmp / "toy.clon")


@pytest.fixture(scope="module")
def server(bundle):
    with ServerProcess(bundle, request_timeout=2.0) as proc:
        run_load(proc, clients=1, rounds=1, good_per_hostile=1)  # warm-up: first inference, lazy imports
        yield proc


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def test_concurrent_bombs_do_not_grow_server_memory(server):
    """4 PNG bombs + 4 npz bombs at once (each ~200 MB decoded on the old server)."""
    bombs = [data for name, data in hostile_requests() if "bomb" in name] * 4
    before = server.vm()["VmHWM"]
    statuses = []
    threads = [threading.Thread(target=lambda d=d: statuses.append(send_raw(server.port, d)[0])) for d in bombs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert statuses == [400] * len(bombs)
    assert (server.vm()["VmHWM"] - before) / 1024 < PEAK_RSS_GROWTH_MB


def test_load_8_clients_hostile_interleaved(server):
    out = run_load(server, clients=8, rounds=1, good_per_hostile=1)
    n = 8 * len(hostile_requests())
    assert out["good_ok"] == out["good_requests"] == n, out["errors"]
    assert out["hostile_answered_4xx_json"] == out["hostile_requests"] == n, out["errors"]
    assert out["peak_rss_growth_mb"] < PEAK_RSS_GROWTH_MB, out
    assert out["health_after"] == "ok"
    assert send_raw(server.port, raw_request("GET", "/health", {}), method="GET")[0] == 200


@pytest.fixture(scope="module")
def default_server(bundle):
    """``clon serve``'s default limits (64 connections, 64 MiB bodies, 128 MiB of bodies in memory)."""
    with ServerProcess(bundle, limits={}) as proc:
        run_attack(proc, "none", seconds=1.0, clients=1, interval=0.2)  # warm-up
        yield proc


@pytest.mark.parametrize("mode", [m for m in ATTACKS if m != "none"])
def test_one_hostile_peer_leaves_good_clients_served(default_server, mode):
    """A few seconds of each attack beside 3 paced good clients: >= 90 % answered within 3 s. The old
    server: idle / slow-header sockets held every connection thread (the good clients got 503s); two
    declared 64 MiB bodies at 1 byte/s reserved the whole body budget (good requests waited > 60 s)."""
    out = run_attack(default_server, mode, seconds=4.0, clients=3, interval=0.4, timeout=3.0)
    assert out["good_requests"] >= 24, out
    assert out["success_rate"] >= 0.9, out
    assert out["p95_ms"] < 1500, out
    assert out["attacker_counts"]["connects"] >= ATTACKS[mode][0], out  # the attack did run
