"""``clon detect`` and ``clon serve``: the torch-free runtime's commands (only stdlib at import time)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from clon import cli_args
from clon.errors import ClonError
from clon.runtime import config as _cfg

# the largest useful request: an npz of uint8 RGB + float64 depth at the runtime's pixel limit is ~11 B/px
MAX_BODY_MB = 1024.0
MAX_CHUNK = 256  # prompts per decoder call; each adds ~0.24 GB at full size (config.DEFAULT_CHUNK)
MAX_KEPT_PER_PROMPT = 1e4  # queries kept per prompt; beyond the decoder's query count every query is kept
MAX_DEPTH_SCALE = 1e4  # depth * scale = mm: one raw unit of 10 m is beyond any depth sensor


class PromptSpecError(ClonError):
    """An ``--add-prompt`` value that is not ``TEXT`` or ``TEXT=OBJ_ID``."""


def parse_add_prompt(spec: str) -> tuple[str, int]:
    """``"red mug=3"`` -> ``("red mug", 3)``; ``"red mug"`` -> ``("red mug", -1)`` (generic: no object)."""
    text, sep, oid = spec.rpartition("=") if "=" in spec else (spec, "", "")
    text = text.strip()
    if not text:
        raise PromptSpecError(f"--add-prompt {spec!r}: the phrase is empty; expected TEXT or TEXT=OBJ_ID (e.g. 'red mug=3')")
    if not sep:
        return text, -1
    try:
        return text, int(oid.strip())
    except ValueError:
        raise PromptSpecError(f"--add-prompt {spec!r}: object id {oid.strip()!r} is not an integer; expected TEXT=OBJ_ID "
                              "(e.g. 'red mug=3'), or TEXT alone for a generic phrase") from None


def _detector_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", required=True, type=Path, help="bundle file written by `clon export`")
    g = p.add_argument_group("onnxruntime")
    g.add_argument("--providers", default="cpu", help="execution providers in priority order, comma separated: cpu, cuda, tensorrt (default: cpu)")
    g.add_argument("--threads", type=cli_args.threads(), default=None, help="intra-op threads per session (default: all cores)")
    g.add_argument("--opt-level", default="all", choices=("none", "basic", "extended", "all"), help="ORT graph optimisation level (default: all)")
    g.add_argument("--engine", default="auto", choices=("auto", *_cfg.ENGINES),
                   help="what runs the graphs: auto (default: on first use of a bundle on this machine every engine/"
                        "precision it can run is gated against onnxruntime and timed, the fastest that passes runs; the "
                        "decision is cached), onnxruntime, or OpenVINO (pip install openvino), which uses the CPU's bf16 "
                        "matrix units (AMX) where it has them; an explicit engine that fails the gate is refused")
    g.add_argument("--compute", default="auto", choices=_cfg.COMPUTE_CHOICES,
                   help="--engine openvino: auto = bf16 where the CPU has bf16 units, else fp32 (default auto)")
    g.add_argument("--unsafe-skip-engine-gate", action="store_true",
                   help="run an explicit --engine/--compute without the engine gate (its outputs may differ from onnxruntime's)")
    p.add_argument("--proposals", default=None, choices=("sam3", "u2net"),
                   help="proposal source: sam3 (the bundle's SAM 3 graphs) or u2net (its U²-Net salient-object graph, "
                        "split into instances at depth edges; labelled 'U²-Net proposals, not SAM 3'); default: sam3 "
                        "where the bundle has SAM 3 graphs, else u2net")
    g = p.add_argument_group("detection (defaults: paper / reference values)")
    d = _cfg.DetectorConfig()
    g.add_argument("--score-threshold", type=cli_args.probability, default=None,
                   help=f"SAM 3 query score sigmoid(logit)*sigmoid(presence) to keep (default {d.score_threshold})")
    g.add_argument("--kept-per-prompt", type=cli_args.positive_float(MAX_KEPT_PER_PROMPT), default=None, metavar="K",
                   help="calibrate the SAM 3 score threshold on the first image so ~K queries per prompt pass "
                        "(for random-weight bundles, whose scores never reach 0.5; overrides --score-threshold; default off)")
    g.add_argument("--tau-iou", type=cli_args.probability, default=None, help=f"mask-IoU NMS threshold over pooled proposals (default {d.tau_iou})")
    g.add_argument("--tau-match", type=cli_args.float_range(-1.0, 1.0), default=None, help=f"keep a detection when its final score exceeds this (default {d.tau_match})")
    g.add_argument("--chunk-size", type=cli_args.positive_int(MAX_CHUNK), default=None,
                   help=f"prompts decoded per SAM 3 decoder call (default {d.chunk_size}; 1-4 on CPU, more on GPU)")
    g.add_argument("--pose", default=None, choices=_cfg.POSE_MODES,
                   help=f"6D pose per detection (default {d.pose}: templates + depth, then ICP on the depth; coarse: no "
                        "ICP; off: none); needs the camera K, and without depth comes from the box size")
    g.add_argument("--prompt-set", default=None, choices=_cfg.PROMPT_SETS,
                   help=f"which prompts to run (ablation; default {d.prompt_set} = generic + every linguistic memory phrase)")
    g.add_argument("--weights", default=None,
                   help=f"cue weights: {', '.join(_cfg.WEIGHT_MODES)} or 'w_sem,w_app,w_geo' (default {d.weights}: the bundle's)")
    g.add_argument("--app-no-patch", default=None, choices=_cfg.APP_NO_PATCH_MODES,
                   help=f"S_app of a proposal with no valid patch: zero (SAM-6D) or drop the cue (default {d.app_no_patch})")
    g.add_argument("--add-prompt", action="append", default=[], metavar="TEXT[=OBJ_ID]",
                   help="extra phrase decoded for every image, embedded with the bundle's text encoder (repeatable)")


def register(sub) -> None:
    """Add ``detect`` and ``serve`` to the top-level parser."""
    p = sub.add_parser(
        "detect",
        help="detect the bundle's objects in images (torch-free)",
        description=(
            "Detect the onboarded objects in an image, a folder of images, or a BOP split/scene folder, and write "
            "BOP detection results (scene_id, image_id, category_id, bbox, score, time, RLE segmentation). "
            "Depth (millimetres after --depth-scale) enables the geometric cue and needs intrinsics (--camera)."
        ),
    )
    p.add_argument("input", type=Path, help="image file, folder of images, BOP split folder (e.g. lmo/test) or one BOP scene folder")
    _detector_args(p)
    p.add_argument("--depth", type=Path, default=None, help="depth file (uint16 PNG/TIFF or .npy) for an image, or a folder of them with the images' names")
    p.add_argument("--depth-scale", type=cli_args.positive_float(MAX_DEPTH_SCALE), default=None, help="depth * scale = mm (BOP depth_scale; default 1, or from --camera)")
    p.add_argument("--depth-units", choices=("mm", "m"), default=None, help="unit of .npy depth arrays (required for .npy)")
    p.add_argument("--camera", type=Path, default=None, help="intrinsics JSON: {cam_K}, {K}, {fx,fy,cx,cy} or a BOP scene_camera.json")
    p.add_argument("--scene-id", type=cli_args.bop_id, default=0, help="scene_id written for plain images (default 0)")
    p.add_argument("--image-id", type=cli_args.bop_id, default=None,
                   help="image_id for a single image, also the entry read from a BOP scene_camera.json "
                        "(default: its numeric file name, else the file's only entry, else 0)")
    p.add_argument("--targets", choices=("bop19", "bop24", "all"), default="all", help="BOP split: which images (targets file or all; default all)")
    p.add_argument("--no-depth", action="store_true", help="BOP split: ignore depth (RGB-only)")
    p.add_argument("--out", type=Path, required=True,
                   help="BOP results JSON to write (a list, BOP format), with a sidecar OUT.meta.json saying where "
                        "the detections came from (random weights, proposal source, bundle sha256, score threshold)")
    p.add_argument("--viz", type=Path, default=None, help="folder for overlay PNGs (masks, boxes, names, scores)")
    p.add_argument("--limit", type=cli_args.positive_int(cli_args.MAX_ID), default=None, help="stop after this many images")
    p.set_defaults(func=_detect)

    p = sub.add_parser(
        "serve",
        help="serve detections over HTTP (127.0.0.1 by default)",
        description="Run the detection server: POST /detect (npz with rgb[, depth_mm, K] or a PNG/JPEG), GET /health. No authentication: keep it on localhost or a trusted network.",
    )
    _detector_args(p)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0 exposes it to the network)")
    p.add_argument("--port", type=cli_args.port, default=8765, help="TCP port (default 8765; 0 = any free port)")
    p.add_argument("--max-body-mb", type=cli_args.positive_float(MAX_BODY_MB), default=64.0,
                   help=f"largest request body accepted (MiB, default 64, at most {MAX_BODY_MB:g})")
    p.set_defaults(func=_serve)


class BundlePathError(ClonError):
    """``--bundle`` names a folder (an object set, most likely) rather than a bundle file."""


def object_set_kind(path: Path) -> str | None:
    """"finished" / "unfinished" when ``path`` is an onboarded object set folder (``clon onboard --out``),
    told by its marker, ``manifest.json`` with format "clon-object-set" (``artifacts/object_set.py``), or
    by ``obj_XXXXXX`` folders without it; None otherwise."""
    from clon.artifacts import object_set

    path = Path(path)
    if not path.is_dir():
        return None
    marker = path / object_set.MANIFEST
    try:
        if marker.is_file() and marker.stat().st_size <= 16 << 20:
            from clon.fileio import loads_json_strict

            if loads_json_strict(marker.read_text()).get("format") == "clon-object-set":
                return "finished"
    except (OSError, UnicodeDecodeError, ValueError, AttributeError, RecursionError):
        pass  # not a readable marker: judged by its object folders below
    return "unfinished" if any(path.glob("obj_[0-9][0-9][0-9][0-9][0-9][0-9]")) else None


def check_bundle_path(path: Path, flag: str = "--bundle") -> None:
    """A folder given as the bundle is refused with the command that makes a bundle from it."""
    path = Path(path)
    if not path.is_dir():
        return  # a missing or broken file is read_bundle's to report
    kind = object_set_kind(path)
    name = path.name or path.absolute().name
    out = path.parent / f"{name}.clon"
    if kind == "finished":
        raise BundlePathError(f"{flag} {path}: that is an object set folder (written by `clon onboard`), not a bundle; "
                              f"make its bundle first: `clon export {path} --random-tiny --out {out}` (or --sam3/--dinov3 "
                              f"for the real weights), then pass {flag} {out}")
    if kind == "unfinished":
        raise BundlePathError(f"{flag} {path}: that is an unfinished object set folder (no manifest.json), not a bundle; "
                              f"finish it with `clon onboard MODELS --out {path}`, then `clon export {path} --out {out}`")
    raise BundlePathError(f"{flag} {path}: is a folder, expected a bundle file (.clon) written by `clon export`")


def choose_engine(args, bundle):
    """The engine choice of ``runtime/engine_choice.py`` for the detector's arguments; stated on stderr."""
    from clon.runtime.engine_choice import choose, describe

    if {v.strip().lower() for v in args.providers.split(",") if v.strip()} - {"cpu", "cpuexecutionprovider"} and args.engine == "auto":
        return {"requested": "auto", "name": "onnxruntime", "engine": "onnxruntime", "compute": "auto",
                "precision": bundle.manifest.precision, "ok": True,
                "gate": f"not gated: the gate runs on the CPU; --providers {args.providers} runs onnxruntime"}
    choice = choose(bundle, args.engine, args.compute, args.threads, getattr(args, "unsafe_skip_engine_gate", False))
    print(describe(choice), file=sys.stderr)
    return choice


def prompt_text_encoder(bundle, prompts, threads):
    """The text encoder for ``--add-prompt``, its phrases checked against the bundle's tokenizer and text
    graph before the engine gate (which can take minutes on first use) rather than after it."""
    if not prompts:
        return None
    from clon.runtime.sessions import SessionOptions
    from clon.runtime.text_encoder import TextEncoder

    if "sam3_text" not in bundle.manifest.graphs:
        raise _cfg.ConfigError("--add-prompt needs the bundle's SAM 3 text graph (sam3_text); this bundle has none")
    encoder = TextEncoder.from_bundle(bundle, SessionOptions(threads=threads))
    encoder.tokenize([text for text, _ in prompts])
    return encoder


def build_detector(args):
    from clon.artifacts.bundle import read_bundle
    from clon.runtime.detector import Detector
    from clon.runtime.engine_choice import session_options

    check_bundle_path(args.bundle)
    prompts = [parse_add_prompt(spec) for spec in args.add_prompt]  # before the (slow) bundle load
    cfg = {name: getattr(args, name) for name in ("score_threshold", "tau_iou", "tau_match", "chunk_size", "prompt_set",
                                                  "app_no_patch", "kept_per_prompt", "pose")
           if getattr(args, name, None) is not None}
    if args.weights is not None:
        cfg["weights"] = _cfg.parse_weights(args.weights)
    bundle = read_bundle(args.bundle)
    encoder = prompt_text_encoder(bundle, prompts, args.threads)
    choice = choose_engine(args, bundle)
    options = session_options(choice, args.threads, opt_level=args.opt_level,
                              providers=tuple(s.strip() for s in args.providers.split(",") if s.strip()))
    det = Detector.from_bundle(bundle, _cfg.DetectorConfig(**cfg), session_options=options,
                               proposals=getattr(args, "proposals", None))
    det.engine_choice = choice  # stated in every output (the detections' meta JSON, the server's /health)
    det._text_encoder = encoder or det._text_encoder
    for text, oid in prompts:
        det.add_prompt(text, oid)
    if det.random_weights:
        print("clon: WARNING: this bundle was built from RANDOM weights - detections are meaningless, timings are real", file=sys.stderr)
    return det


def _bop_input(inp: Path):
    """(dataset, scene_id or None) when ``inp`` is a BOP split folder or one scene folder of it, else None."""
    from clon.runtime import inputs as rio

    if not inp.exists():
        raise rio.InputError(f"{inp}: input not found")
    is_scene = inp.is_dir() and (inp / "scene_camera.json").is_file()
    is_split = inp.is_dir() and not is_scene and any((d / "scene_camera.json").is_file() for d in inp.iterdir() if d.is_dir())
    if not (is_split or is_scene):
        return None
    from clon.artifacts.bop_dataset import BopDataset

    split_dir = inp if is_split else inp.parent
    return BopDataset(split_dir.parent, split_dir.name), (int(inp.name) if is_scene else None)


def image_ids(files: list[Path], image_id: int | None) -> list[int | None]:
    """BOP image_id of each file: ``--image-id`` for a single file, else the numeric file names when they are
    distinct, else None (not known: written as the file's index, and a scene_camera.json must then hold
    exactly one entry, ``runtime.io.parse_camera``)."""
    if len(files) == 1 and image_id is not None:
        return [int(image_id)]
    if all(f.stem.isdigit() for f in files) and len({int(f.stem) for f in files}) == len(files):
        return [int(f.stem) for f in files]
    return [None] * len(files)


def _file_jobs(args):
    """(scene_id, image_id, rgb_loader, depth_loader, K, name) for every image file of the input."""
    from clon.runtime import inputs as rio

    inp: Path = args.input
    files = rio.list_images(inp) if inp.is_dir() else [inp]
    ids = image_ids(files, args.image_id)
    raw_cam = rio.read_camera_json(args.camera) if args.camera is not None else None
    for idx, (f, im_id) in enumerate(zip(files, ids)):
        K = ds_scale = None
        if raw_cam is not None:
            K, ds_scale = rio.parse_camera(raw_cam, str(args.camera), im_id)
        scale = args.depth_scale if args.depth_scale is not None else ds_scale
        depth = None
        if args.depth is not None:
            dpath = args.depth
            if dpath.is_dir():
                cands = [dpath / (f.stem + ext) for ext in (".png", ".tif", ".tiff", ".npy")]
                dpath = next((c for c in cands if c.is_file()), None)
                if dpath is None:
                    raise rio.InputError(f"{args.depth}: no depth file named {f.stem}.png|tif|npy for image {f}")
            depth = (lambda f=f, dpath=dpath, scale=scale: rio.read_depth(dpath, rio.image_size(f), scale, args.depth_units))
        yield args.scene_id, (idx if im_id is None else im_id), (lambda f=f: rio.read_image(f)), depth, K, f.stem


def _results(args, det):
    """(number of images, iterator of (scene_id, image_id, name, rgb, detections)) over the input."""
    bop_input = _bop_input(args.input)
    if bop_input is not None:
        from clon.runtime.batch import detect_split, split_images

        ds, scene_id = bop_input
        pairs = split_images(ds, args.targets, scene_id)
        if args.limit is not None:
            pairs = pairs[: args.limit]
        split = detect_split(det, ds, pairs, use_depth=not args.no_depth, require_depth=False)
        return len(pairs), ((r.scene_id, r.im_id, f"{r.scene_id:06d}_{r.im_id:06d}", r.rgb, r.detections) for r in split)
    jobs = list(_file_jobs(args))
    if args.limit is not None:
        jobs = jobs[: args.limit]

    def run():
        for scene_id, image_id, load_rgb, load_depth, K, name in jobs:
            rgb = load_rgb()
            depth = load_depth() if load_depth is not None else None
            yield scene_id, image_id, name, rgb, det(rgb, depth_mm=depth, K=K)  # K alone: poses from the box size

    return len(jobs), run()


def _detect(args) -> int:
    from tqdm import tqdm

    from clon.artifacts.bop_results import write_pose_results, write_results
    from clon.fileio import check_output_dir, check_output_file
    from clon.runtime.viz import write_overlay

    check_output_file(args.out, "--out")  # refuse now, not after detecting every image
    if args.viz is not None:
        check_output_dir(args.viz, "--viz")
    det = build_detector(args)
    n_images, results = _results(args, det)
    records: list[dict] = []
    poses: list[dict] = []
    totals: dict[str, float] = {}
    rows: list[str] = []
    for scene_id, image_id, name, rgb, dets in tqdm(results, total=n_images, desc="detect", unit="image", disable=n_images < 2):
        records.extend(dets.to_bop(scene_id, image_id))
        poses.extend(dets.to_bop_poses(scene_id, image_id))
        rows.extend(detection_rows(name, dets, limit=MAX_SUMMARY_ROWS + 1 - len(rows)))
        for k, v in dets.timings.items():
            totals[k] = totals.get(k, 0.0) + v
        if args.viz is not None:
            write_overlay(args.viz / f"{name}.png", rgb, dets, title=name)
    write_results(args.out, records)
    pose_csv = write_pose_results(pose_results_path(args.out), poses)
    meta = write_meta(args.out, det, n_images, len(records))
    n = max(1, n_images)
    stages = ", ".join(f"{k} {v / n:.3f}" for k, v in totals.items() if v > 0)
    print(f"clon detect: {len(records)} detections in {n_images} image(s); mean s/image: {stages}")
    for line in summary_lines(rows, len(records), det.random_weights, threshold_set=args.kept_per_prompt is not None
                              or args.score_threshold is not None):
        print(line)
    print(f"clon detect: wrote {Path(args.out).absolute()} (BOP results) and {meta.absolute()} (where they came from)")
    print(f"clon detect: wrote {pose_csv.absolute()} (BOP pose results, {len(poses)} poses: scene_id,im_id,obj_id,score,R,t,time)")
    if det.random_weights:
        print("clon detect: RANDOM WEIGHTS - these detections are meaningless (the data path and timings are real)")
    return 0


def pose_results_path(out: Path) -> Path:
    """Where ``clon detect --out OUT.json`` puts its BOP pose results: OUT_poses.csv beside it."""
    out = Path(out)
    return out.with_name(f"{out.stem}_poses.csv")


MAX_SUMMARY_ROWS = 50  # detections listed on the terminal; the results file has them all


def detection_rows(image: str, dets, limit: int = MAX_SUMMARY_ROWS) -> list[str]:
    """One line per detection of one image (at most ``limit``): image, name (``printable``: names come
    from bundles), score and box x0,y0,x1,y1 in pixels."""
    from clon.display import printable

    out = []
    for k in range(min(len(dets), max(0, limit))):
        x0, y0, x1, y1 = (float(v) for v in dets.boxes_xyxy[k])
        out.append(f"  {printable(image, limit=40)}  {printable(dets.object_names[k], limit=40)}  "
                   f"score {float(dets.scores[k]):.3f}  box {x0:.0f},{y0:.0f},{x1:.0f},{y1:.0f}")
    return out


def summary_lines(rows: list[str], n_detections: int, random_weights: bool, threshold_set: bool) -> list[str]:
    """The per-detection lines ``clon detect`` prints, capped at ``MAX_SUMMARY_ROWS``; with none, "0
    detections", and for a random-weight bundle at SAM 3's own threshold (``threshold_set`` False: no
    --kept-per-prompt or --score-threshold) the reason and the flag that fixes it (random scores stay
    below 0.5, so no query is ever kept)."""
    if n_detections == 0:
        lines = ["  0 detections"]
        if random_weights and not threshold_set:
            lines.append("  hint: this bundle has RANDOM weights, whose SAM 3 scores never pass its 0.5 threshold; "
                         "add --kept-per-prompt 10 to calibrate the threshold so ~10 queries per prompt are kept")
        return lines
    shown = rows[:MAX_SUMMARY_ROWS]
    if n_detections > len(shown):
        shown.append(f"  ... and {n_detections - len(shown)} more (all are in the results file)")
    return shown


def meta_path(out: Path) -> Path:
    """The labels sidecar of a results file: ``dets.json`` -> ``dets.meta.json``."""
    out = Path(out)
    return out.with_name(f"{out.stem if out.suffix == '.json' else out.name}.meta.json")


def run_labels(det, n_images: int, n_detections: int, results: Path) -> dict:
    """What produced a results file: it stays a BOP list, so its labels go beside it."""
    from dataclasses import asdict

    return {
        "results": Path(results).name,
        "random_weights": bool(det.random_weights),
        "source": det.source,
        "bundle": str(det.bundle.path),
        "bundle_manifest_sha256": getattr(det.bundle, "manifest_sha256", None),
        "score_threshold": det.score_threshold,
        "calibration": det.calibration,
        "engine": getattr(det, "engine_choice", None),
        # which networks made the proposals and the descriptors, with their weights' provenance
        "networks": {k: {f: v.get(f) for f in ("name", "source", "random_weights", "provenance") if f in v}
                     for k, v in det.bundle.manifest.models.items() if isinstance(v, dict)},
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(det.config).items()},
        "images": int(n_images),
        "detections": int(n_detections),
    }


def write_meta(out: Path, det, n_images: int, n_detections: int) -> Path:
    from clon.fileio import write_json_atomic

    return write_json_atomic(meta_path(out), run_labels(det, n_images, n_detections, out))


def _serve(args) -> int:
    from clon.runtime.server import make_server

    det = build_detector(args)
    server = make_server(det, args.host, args.port, max(1, int(args.max_body_mb * 1024 * 1024)), log=lambda m: print(m, file=sys.stderr))
    host, port = server.server_address[:2]
    print(f"clon serve: listening on http://{host}:{port} (POST /detect, GET /health); Ctrl-C stops", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
