"""``--engine auto``: gate every engine/precision this CPU and bundle can run, time each, run the fastest
that passes, and remember the decision.

Candidates: onnxruntime on the bundle's own graphs (the gate's reference: fp32 for an fp32 bundle, int8 for
an int8 one), OpenVINO fp32, and OpenVINO bf16 where the CPU has bf16 matrix units (``amx_bf16`` /
``avx512_bf16`` in /proc/cpuinfo and OpenVINO's BF16 capability). Each is gated by ``engine_check`` on a
scene of the bundle's own objects and timed on it (a warm detection). Where OpenVINO bf16 fails on some graphs
but not all, ``openvino-bf16-mixed`` (those graphs in fp32) is gated too (``mixed_candidate``). The record is cached as JSON under
``<CLON_CACHE>/engine_choice/``, keyed on the bundle's manifest sha256, the engine versions and the CPU
flags, and verified like the graph cache: a record whose key or content hash does not match is gated
again (with a warning), never trusted. An explicit engine that failed the gate is refused by name unless
``unsafe_skip_gate``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from clon import __version__
from clon.errors import ClonError
from clon.fileio import loads_json_strict, write_json_atomic

REFERENCE = "onnxruntime"
CPU_FLAGS = ("amx_bf16", "amx_int8", "amx_tile", "avx512_bf16", "avx512_vnni", "avx512f", "avx2")
SCHEMA = "clon.engine-choice/1"
UNSAFE_FLAG = "--unsafe-skip-engine-gate"
BF16, MIXED = "openvino-bf16", "openvino-bf16-mixed"
GATED_GRAPHS = ("sam3_vision", "sam3_text", "sam3_decoder", "sam3_mask", "dinov3")  # sam3_text runs at export


class EngineGateError(ClonError):
    """An engine/precision that failed the engine gate for this bundle was asked for explicitly."""


def cpu_flags(cpuinfo: str | None = None) -> tuple[str, ...]:
    """The CPU flags of ``CPU_FLAGS`` this machine reports (first ``flags`` line of /proc/cpuinfo)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            cpuinfo = ""
    line = next((ln for ln in cpuinfo.splitlines() if ln.startswith("flags")), "")
    have = set(line.partition(":")[2].split())
    return tuple(f for f in CPU_FLAGS if f in have)


def engine_versions() -> dict[str, str | None]:
    import onnxruntime

    try:
        import openvino

        ov = openvino.__version__
    except ImportError:
        ov = None
    return {"onnxruntime": onnxruntime.__version__, "openvino": ov, "clon": __version__}


def candidates(bundle, flags: tuple[str, ...], versions: dict) -> tuple[list[dict], list[dict]]:
    """(candidates to gate, ones skipped with the reason); each {name, engine, compute, precision}."""
    precision = bundle.manifest.precision
    run = [{"name": f"onnxruntime-{precision}", "engine": "onnxruntime", "compute": "auto", "precision": precision}]
    skipped = []
    if precision != "int8":
        skipped.append({"name": "onnxruntime-int8", "reason": "this bundle has no int8 graphs (`clon export --precision "
                                                              "int8` writes an int8 bundle)"})
    if versions.get("openvino") is None:
        skipped.append({"name": "openvino-*", "reason": "openvino is not installed (pip install openvino)"})
        return run, skipped
    if precision != "fp32":
        skipped.append({"name": "openvino-*", "reason": f"OpenVINO runs the fp32 graphs; this bundle is {precision}"})
        return run, skipped
    ungated = sorted(set(bundle.manifest.graphs) - set(GATED_GRAPHS))
    if ungated:
        skipped.append({"name": "openvino-*", "reason": f"the engine gate does not cover graph(s) {', '.join(ungated)}"})
        return run, skipped
    run.append({"name": "openvino-fp32", "engine": "openvino", "compute": "fp32", "precision": "fp32"})
    if {"amx_bf16", "avx512_bf16"} & set(flags):
        run.append({"name": "openvino-bf16", "engine": "openvino", "compute": "bf16", "precision": "bf16"})
    else:
        skipped.append({"name": "openvino-bf16", "reason": "this CPU has no bf16 matrix units (no amx_bf16 / avx512_bf16)"})
    return run, skipped


def decision_key(bundle, flags: tuple[str, ...], versions: dict, threads: int | None) -> dict:
    return {"bundle_manifest_sha256": bundle.manifest_sha256, "versions": versions, "cpu_flags": list(flags),
            "threads": threads}


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def cache_path(bundle, key: dict) -> Path:
    """``<CLON_CACHE>/engine_choice/<sha256 of the key>.json`` (beside the graph cache ``<CLON_CACHE>/bundles``)."""
    return Path(bundle.cache_dir).parent / "engine_choice" / f"{_digest(key)}.json"


def read_record(path: Path, key: dict, log=None) -> dict | None:
    """The cached record at ``path`` when it is intact and made for ``key``; else None (and a warning)."""
    if not path.is_file():
        return None
    try:
        rec = loads_json_strict(path.read_text())
        ok = (isinstance(rec, dict) and rec.get("schema") == SCHEMA and rec.get("key") == key
              and rec.get("sha256") == _digest({k: v for k, v in rec.items() if k != "sha256"}))
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
        ok = False
    if not ok:
        (log or _stderr)(f"clon: WARNING: engine decision {path} does not verify (damaged or not this bundle/machine's): "
                         "gating the engines again")
        return None
    return rec


def write_record(path: Path, key: dict, results: dict, skipped: list[dict]) -> dict:
    rec = {"schema": SCHEMA, "key": key, "results": results, "skipped": skipped}
    rec["sha256"] = _digest(rec)
    write_json_atomic(path, rec)
    return rec


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def gate_candidate(bundle, cand: dict, threads: int | None, reference=None) -> dict:
    """Gate and time one candidate. The reference passes by definition; its time is the fp32 side of the gate
    (``reference``: an ``engine_check.Reference`` shared by the candidates, so it runs once)."""
    from clon.runtime.engine_check import check_engine, first_failure

    if cand["engine"] == REFERENCE:
        return {**cand, "gate": "reference", "ok": True, "seconds": None}
    report = check_engine(bundle, session_options(cand, threads), reference=reference)
    return {**cand, "gate": report["verdict"], "ok": bool(report["ok"]), "seconds": report["seconds"],
            "seconds_reference": report["seconds_fp32"], "failure": None if report["ok"] else first_failure(report),
            "random_weights": report["random_weights"], "graphs": [r["graph"] for r in report["graphs"]],
            "failed_graphs": [r["graph"] for r in report["graphs"] if not r["ok"]]}


def mixed_candidate(results: dict) -> dict | None:
    """OpenVINO bf16 with the graphs that failed its gate in fp32, when bf16 failed on some graphs but not all:
    the encoder, which is most of an image's time, keeps the matrix units when only another graph's outputs
    drift (e.g. a decoder's presence logits). Gated as a whole like any candidate; None when not applicable."""
    bf16 = results.get(BF16)
    if bf16 is None or bf16["ok"] or MIXED in results:
        return None
    failed = bf16.get("failed_graphs") or []
    if not failed or len(failed) >= len(bf16.get("graphs") or []):
        return None
    return {"name": MIXED, "engine": "openvino", "compute": "bf16", "precision": "bf16", "fp32_graphs": list(failed)}


def session_options(choice: dict, threads: int | None = None, **kw):
    """SessionOptions that run what a candidate or a choice names (its per-graph fp32 fallbacks included)."""
    from clon.runtime.sessions import SessionOptions

    return SessionOptions(threads=threads, engine=choice["engine"], compute=choice["compute"],
                          fp32_graphs=tuple(choice.get("fp32_graphs") or ()), **kw)


def gated_results(bundle, names: list[str] | None, threads: int | None, log=None) -> dict:
    """The cached record, completed with the candidates ``names`` (all when None) not gated yet."""
    flags, versions = cpu_flags(), engine_versions()
    key = decision_key(bundle, flags, versions, threads)
    path = cache_path(bundle, key)
    rec = read_record(path, key, log) or {"results": {}}
    run, skipped = candidates(bundle, flags, versions)
    todo = [c for c in run if (names is None or c["name"] in names) and c["name"] not in rec["results"]]
    results = dict(rec["results"])
    gated = [c for c in todo if c["engine"] != REFERENCE]
    from clon.runtime.engine_check import Reference  # lazy: computes nothing until a candidate is gated
    from clon.runtime.sessions import SessionOptions

    reference = Reference(bundle, SessionOptions(threads=threads))
    for cand in todo:
        if cand in gated:
            (log or _stderr)(f"clon: engine gate {gated.index(cand) + 1}/{len(gated)}: {cand['name']} vs onnxruntime on a "
                             "scene of the bundle's objects (first use of this bundle on this machine)")
        results[cand["name"]] = gate_candidate(bundle, cand, threads, reference)
    mixed = mixed_candidate(results) if names is None else None
    if mixed is not None:
        (log or _stderr)(f"clon: engine gate: {MIXED} (bf16, with {', '.join(mixed['fp32_graphs'])} in fp32: bf16 failed "
                         "the gate there) vs onnxruntime")
        results[MIXED] = gate_candidate(bundle, mixed, threads, reference)
        todo.append(mixed)
    if todo:
        rec = write_record(path, key, results, skipped)
    return {"results": results, "skipped": skipped, "cache": str(path), "from_cache": not todo,
            "candidates": [c["name"] for c in run]}


def seconds_of(r: dict, results: dict) -> float | None:
    """A candidate's warm detection time on the gate scene; the reference's is the gates' fp32 side (their minimum)."""
    if r["engine"] != REFERENCE:
        return r["seconds"]
    ref_times = [x["seconds_reference"] for x in results.values() if x.get("seconds_reference") is not None]
    return min(ref_times) if ref_times else None


def fastest(results: dict) -> dict:
    """The passing candidate with the lowest warm detection time (the reference on a tie or with nothing timed)."""
    timed = [(seconds_of(r, results) or 0.0, r["engine"] != REFERENCE, r) for r in results.values() if r["ok"]]
    return min(timed, key=lambda x: (x[0], x[1]))[2]


def explicit_name(bundle, engine: str, compute: str, flags: tuple[str, ...]) -> str:
    if engine == REFERENCE:
        return f"onnxruntime-{bundle.manifest.precision}"
    if compute == "auto":
        compute = "bf16" if {"amx_bf16", "avx512_bf16"} & set(flags) else "fp32"
    return f"openvino-{compute}"


def choose(bundle, engine: str, compute: str, threads: int | None, unsafe_skip_gate: bool = False, log=None) -> dict:
    """{engine, compute, precision, gate, ...} to run ``bundle`` with: ``engine`` "auto" picks the fastest
    gated candidate; an explicit one is gated (cached) and refused by name when it failed."""
    if engine != "auto" and (engine == REFERENCE or unsafe_skip_gate):
        gate = "reference (not gated: onnxruntime runs the bundle's own graphs)" if engine == REFERENCE else \
            f"SKIPPED ({UNSAFE_FLAG}): not gated, outputs may differ from onnxruntime's"
        name = explicit_name(bundle, engine, compute, cpu_flags())
        return {"requested": engine, "name": name, "engine": engine, "compute": compute,
                "precision": name.split("-", 1)[1], "gate": gate, "ok": engine == REFERENCE}
    name = None if engine == "auto" else explicit_name(bundle, engine, compute, cpu_flags())
    got = gated_results(bundle, None if name is None else [name, f"onnxruntime-{bundle.manifest.precision}"], threads, log)
    if name is not None and name not in got["results"]:
        reason = next((s["reason"] for s in got["skipped"] if s["name"] in (name, "openvino-*")), "not a candidate here")
        raise EngineGateError(f"--engine {engine} --compute {compute}: {name} cannot run this bundle here: {reason}")
    pick = fastest(got["results"]) if name is None else got["results"][name]
    if not pick["ok"]:
        raise EngineGateError(f"--engine {engine} --compute {compute}: {name} FAILED the engine gate on {bundle.path}: "
                              f"{pick['failure']}; run `clon bundle check-engine {bundle.path} --compute {pick['compute']}` "
                              f"for the report, or pass {UNSAFE_FLAG} to run it anyway")
    tried = {n: {"gate": r["gate"], "ok": r["ok"], "seconds": seconds_of(r, got["results"]), "failure": r.get("failure")}
             for n, r in got["results"].items()}
    return {"requested": engine, "name": pick["name"], "engine": pick["engine"], "compute": pick["compute"],
            "precision": pick["precision"], "fp32_graphs": list(pick.get("fp32_graphs") or []), "gate": pick["gate"],
            "ok": True, "tried": tried, "skipped": got["skipped"], "cache": got["cache"], "from_cache": got["from_cache"]}


def describe(choice: dict) -> str:
    """One line for stderr: what runs the graphs and why."""
    how = "chosen by --engine auto (the fastest that passed the gate)" if choice["requested"] == "auto" else "as asked"
    cached = " (decision cached)" if choice.get("from_cache") else ""
    fp32 = f" ({', '.join(choice['fp32_graphs'])} in fp32)" if choice.get("fp32_graphs") else ""
    return f"clon: engine {choice['name']}{fp32} {how}; gate: {choice['gate']}{cached}"


def auto_session_options(bundle, threads: int | None = None, log=None):
    """(SessionOptions, choice) of ``--engine auto`` for callers without engine flags (``clon robot pick``)."""
    choice = choose(bundle, "auto", "auto", threads, log=log)
    (log or _stderr)(describe(choice))
    return session_options(choice, threads), choice
