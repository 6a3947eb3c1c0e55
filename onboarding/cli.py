"""`clon onboard`: CAD models -> an onboarded object set (templates, linguistic memory, cue statistics)."""

from __future__ import annotations

import argparse

from clon import cli_args
from clon.display import printable
from clon.fileio import check_output_dir, remove_stale_temps

SAMPLE_STAGING = ".sample-pybullet"  # inside --out: the converted sample meshes onboarding reads

VLM_HELP = """where the linguistic memory comes from:
  fallback             no model: dominant template colour ("Yellow object"), labelled colour-fallback
  qwen:ID_OR_DIR       Qwen2.5-VL via transformers (hub id or local folder), greedy decoding
  openai:URL#MODEL     OpenAI-compatible chat-completions server, e.g.
                       openai:http://127.0.0.1:8000/v1#Qwen/Qwen2.5-VL-7B-Instruct (vLLM, Ollama, llama.cpp)
  json:FILE            phrases you wrote, paper LM-O format {"-1": [...], "0": [...]} (keys: obj_XXXXXX
                       or the 0-based position of the object in the set)
(default: fallback)"""


def register(sub) -> None:
    """Add ``clon onboard`` to the top-level parser."""
    p = sub.add_parser(
        "onboard",
        help="CAD models -> 42 RGB-D templates, linguistic memory, e_app/g_dis (an onboarded object set)",
        description=(
            "Onboard an object set: render 42 RGB-D templates per object (icosphere level 1, 640x480, LINEMOD "
            "intrinsics), write each object's linguistic memory with a VLM (or a fallback), and compute the "
            "object-set statistics e_app and g_dis, and the set's BOP models folder (DIR/models, for clon synth "
            "--models). Re-running the same inputs on the same --out reuses finished objects; into a set that holds "
            "other objects, pass --add or --replace NAME."
        ),
        epilog=VLM_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("models", nargs="*", metavar="MODELS",
                   help="a BOP models/ folder (obj_XXXXXX.ply in mm + models_info.json) or mesh files (.ply/.obj/.glb)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder of the onboarded object set")
    p.add_argument("--sample", choices=["pybullet"],
                   help="onboard the embedded sample set (duck, mug, jenga, lego, teddy from pybullet_data); "
                        "its BOP models folder is written to DIR/models")
    p.add_argument("--vlm", default="fallback", metavar="SPEC", help="linguistic-memory backend (see below)")
    p.add_argument("--metadata", default=None, metavar="TEXT",
                   help='set-level tag added to prompt Rule 2, e.g. "industrial object" (the paper\'s sentence)')
    p.add_argument("--units", default="mm", choices=["mm", "cm", "m"], help="units of the input meshes (BOP: mm)")
    p.add_argument("--names", default=None, metavar="A,B,...", help="comma-separated human names, one per object")
    p.add_argument("--distance-mm", type=cli_args.positive_float(1e6), default=None,
                   help="fixed template camera distance (CNOS: 400); default 2 x object diameter")
    p.add_argument("--no-previews", action="store_true", help="do not write PNG previews (views/)")
    edit = p.add_mutually_exclusive_group()
    edit.add_argument("--add", action="store_true",
                      help="append the inputs to the objects already in DIR (new ids after the largest; the others untouched)")
    edit.add_argument("--replace", default=None, metavar="NAME|ID",
                      help="replace that one object of DIR by the single input, keeping its id")
    p.set_defaults(func=run_onboard)

    o = sub.add_parser("objects", help="list or remove the objects of an onboarded object set",
                       description="Inspect or edit an onboarded object set (clon onboard --out DIR) one object at a time.")
    osub = o.add_subparsers(dest="objects_command", metavar="ACTION", required=True)
    ls = osub.add_parser("list", help="id, name, phrase source, views and e_app of every object")
    ls.add_argument("set", metavar="SET", help="an onboarded object set folder")
    ls.set_defaults(func=run_objects_list)
    rm = osub.add_parser("remove", help="remove one object; the others keep their ids, e_app and g_dis are recomputed",
                         description="Remove one object from a set. The other objects keep their ids and files; the set's "
                                     "manifest, e_app, g_dis and models folder are rewritten for the remaining objects, "
                                     "as a fresh onboarding of them gives. A bundle exported from the set no longer "
                                     "matches it: re-export it.")
    rm.add_argument("set", metavar="SET", help="an onboarded object set folder")
    rm.add_argument("object", metavar="NAME|ID", help="the object's name or id (clon objects list)")
    rm.set_defaults(func=run_objects_remove)


def run_onboard(args) -> int:
    out = check_output_dir(args.out, "--out")
    if out.is_dir():
        remove_stale_temps(out)  # temps of a killed run (object folders: the object set cleans its own)
    return _run_onboard(args, out)


def _run_onboard(args, out) -> int:
    from clon.onboarding.meshes import ObjectInputError
    from clon.onboarding.onboard import OnboardConfig, onboard

    inputs = list(args.models)
    if args.sample:
        if inputs:
            raise ObjectInputError("give either MODELS or --sample, not both")
        from clon.onboarding.sample_set import write_pybullet_sample

        # converted beside the set (not into DIR/models, which the onboarding writes from what it onboards)
        inputs = [str(write_pybullet_sample(out / SAMPLE_STAGING))]
    if not inputs:
        raise ObjectInputError("no object models given: pass a BOP models/ folder, mesh files, or --sample pybullet")
    names = [n.strip() for n in args.names.split(",")] if args.names else None
    config = OnboardConfig(out=out, vlm=args.vlm, metadata=args.metadata, units=args.units, names=names,
                           distance_mm=args.distance_mm, previews=not args.no_previews, add=args.add,
                           replace=args.replace)
    report = onboard(inputs, config)
    mem = report.memory
    print(f"onboarded {len(mem.objects)} objects -> {out} "
          f"({len(report.rendered)} rendered, {len(report.reused)} reused)")
    for o in mem.objects:
        t = report.render_seconds.get(o.info.obj_id)
        timing = f"{t:.2f} s render" if t is not None else "reused"
        print(f"  {o.info.obj_id:>4} {printable(o.info.name):<16} e_app {o.e_app:.3f}  [{timing}]  {o.memory.source}: "
              + "; ".join(printable(ph) for ph in o.memory.phrases))
    print(f"  set: e_app {mem.e_app:.3f}  g_dis {mem.g_dis:.3f}  generic prompts {[printable(g) for g in mem.generic_prompts]}")
    print(f"  BOP models folder: {printable(out / 'models')} (clon synth --models)")
    for w in report.warnings:
        print(f"warning: {printable(w, limit=1000)}")
    return 0


def run_objects_list(args) -> int:
    from clon.artifacts.object_set import list_objects

    rows = list_objects(args.set)
    print(f"{'id':>4}  {'name':<16} {'phrases from':<20} {'views':>5}  e_app")
    for r in rows:
        print(f"{r['obj_id']:>4}  {printable(r['name'], limit=60):<16} {printable(r['memory_source'], limit=60):<20} "
              f"{r['n_views']:>5}  {r['e_app']:.3f}")
    return 0


def run_objects_remove(args) -> int:
    from clon.artifacts.object_set import read_manifest, remove_object

    before = read_manifest(args.set)
    gone, mem = remove_object(args.set, args.object)
    print(f"removed object {gone['obj_id']} '{printable(gone.get('name', ''), limit=60)}' from {printable(args.set)}; "
          f"{len(mem.objects)} objects left (ids {[o.info.obj_id for o in mem.objects]})")
    print(f"  set: e_app {float(before['e_app']):.3f} -> {mem.e_app:.3f}  g_dis {float(before['g_dis']):.3f} -> {mem.g_dis:.3f}"
          "  (re-export bundles made from this set)")
    return 0
