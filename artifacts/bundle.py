"""The bundle: the ONE file that travels to the robot-side machine.

A ZIP container with stored (uncompressed) members, so ONNX graphs are extracted with one copy::

    manifest.json          schema, versions, models (+ random-weights flag), preprocessing, objects,
                           prompts, cue weights and their inputs, parity, sha256 + size of every member
    arrays.safetensors     precomputed arrays (prompt text features, template descriptors, poses, ...)
    models/<graph>.onnx    ONNX graphs (+ external data files beside them, same relative names)
    tokenizer/tokenizer.json

Reading never executes code from the file (JSON + safetensors + ONNX only, no pickle). Every member is
checked against its sha256 before first use; large members are extracted once to a cache folder keyed
by the manifest's hash, so a second open costs nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clon.errors import ClonError

BUNDLE_SCHEMA = 1
MANIFEST = "manifest.json"
ARRAYS = "arrays.safetensors"
_MEMBER_NAME = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")
_CHUNK = 1 << 22


class BundleError(ClonError):
    """The bundle file is missing, not a bundle, truncated, tampered with or of an unknown schema."""


def default_cache_dir() -> Path:
    return Path(os.environ.get("CLON_CACHE", Path.home() / ".cache" / "clon")) / "bundles"


def _check_member_name(name: str) -> None:
    if not _MEMBER_NAME.match(name) or ".." in name.split("/") or name == MANIFEST:
        raise BundleError(f"invalid bundle member name {name!r}")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def write_bundle(path: str | os.PathLike, manifest: dict, files: dict[str, Path], arrays: dict[str, np.ndarray]) -> Path:
    """Write ``manifest`` + member ``files`` + ``arrays`` as one bundle, atomically.

    The manifest's ``members`` and ``schema`` fields are filled in here. A crash or a full disk leaves
    no file at ``path`` (only a removed temp file), never a bundle that looks valid.
    """
    from safetensors.numpy import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for name in files:
        _check_member_name(name)
        if not Path(files[name]).is_file():
            raise BundleError(f"bundle member {name!r}: source file {files[name]} does not exist")
    manifest = dict(manifest)
    manifest["schema"] = BUNDLE_SCHEMA
    members: dict[str, dict] = {}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_arrays = Path(tmp + ".arrays")
    try:
        save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp_arrays))
        sources = {ARRAYS: tmp_arrays, **{k: Path(v) for k, v in files.items()}}
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, src in sources.items():
                h = hashlib.sha256()
                size = 0
                with open(src, "rb") as fin, zf.open(name, "w", force_zip64=True) as fout:
                    for chunk in iter(lambda: fin.read(_CHUNK), b""):
                        h.update(chunk)
                        size += len(chunk)
                        fout.write(chunk)
                members[name] = {"sha256": h.hexdigest(), "size": size}
            manifest["members"] = members
            zf.writestr(MANIFEST, json.dumps(manifest, indent=1, sort_keys=True, default=_json_default))
        os.replace(tmp, path)
    except OSError as exc:
        raise BundleError(f"could not write bundle {path}: {exc}") from exc
    finally:
        for p in (Path(tmp), tmp_arrays):
            if p.exists():
                p.unlink()
    return path


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"manifest value of type {type(obj).__name__} is not JSON serialisable")


@dataclass
class Bundle:
    """An opened, structurally checked bundle. Members are hash-verified on first use."""

    path: Path
    manifest: dict
    manifest_sha256: str
    cache_dir: Path
    _arrays: dict | None = field(default=None, repr=False)

    @property
    def random_weights(self) -> bool:
        return bool(self.manifest.get("random_weights", False))

    @property
    def members(self) -> dict[str, dict]:
        return self.manifest["members"]

    def has(self, name: str) -> bool:
        return name in self.members

    def _require(self, name: str) -> dict:
        if name not in self.members:
            raise BundleError(f"{self.path}: bundle has no member {name!r} (members: {', '.join(sorted(self.members))})")
        return self.members[name]

    def member_bytes(self, name: str) -> bytes:
        """Read a member into memory and verify its checksum (for small members)."""
        meta = self._require(name)
        try:
            with zipfile.ZipFile(self.path) as zf:
                data = zf.read(name)
        except Exception as exc:  # zipfile raises many types on damaged files
            raise BundleError(f"{self.path}: member {name!r} cannot be read ({type(exc).__name__}: {exc})") from exc
        if len(data) != meta["size"] or hashlib.sha256(data).hexdigest() != meta["sha256"]:
            raise BundleError(f"{self.path}: member {name!r} fails its sha256 check (tampered or damaged)")
        return data

    def member_path(self, name: str) -> Path:
        """Extract a member (verified) to the cache once and return its path there."""
        meta = self._require(name)
        dest = self.cache_dir / self.manifest_sha256[:24] / name
        marker = dest.with_name(dest.name + ".verified")
        if dest.is_file() and marker.is_file() and dest.stat().st_size == meta["size"]:
            return dest
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + f".{os.getpid()}.part")
        h = hashlib.sha256()
        try:
            with zipfile.ZipFile(self.path) as zf, zf.open(name) as fin, open(tmp, "wb") as fout:
                for chunk in iter(lambda: fin.read(_CHUNK), b""):
                    h.update(chunk)
                    fout.write(chunk)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise BundleError(f"{self.path}: cannot extract member {name!r} to {dest.parent}: {exc}") from exc
        except Exception as exc:
            tmp.unlink(missing_ok=True)
            raise BundleError(f"{self.path}: member {name!r} cannot be read ({type(exc).__name__}: {exc})") from exc
        if h.hexdigest() != meta["sha256"]:
            tmp.unlink(missing_ok=True)
            raise BundleError(f"{self.path}: member {name!r} fails its sha256 check (tampered or damaged)")
        os.replace(tmp, dest)
        marker.write_text(meta["sha256"])
        return dest

    def graph_path(self, graph: str) -> Path:
        """Path of an ONNX graph, with its external-data files extracted beside it."""
        info = self.manifest.get("graphs", {}).get(graph)
        if info is None:
            raise BundleError(f"{self.path}: bundle has no graph {graph!r} (graphs: {', '.join(self.manifest.get('graphs', {}))})")
        for extra in info.get("external_data", []):
            self.member_path(extra)
        return self.member_path(info["member"])

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            from safetensors.numpy import load

            data = self.member_bytes(ARRAYS)
            try:
                self._arrays = load(data)
            except Exception as exc:
                raise BundleError(f"{self.path}: {ARRAYS} is not a valid safetensors file ({exc})") from exc
        return self._arrays

    def verify_all(self) -> None:
        """Hash every member now (``clon bundle inspect --verify``)."""
        for name in self.members:
            if name.endswith(".onnx") or ".onnx" in name:
                self.member_path(name)
            else:
                self.member_bytes(name)


def read_bundle(path: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> Bundle:
    """Open a bundle: check that it is a zip with a readable manifest of a known schema whose members
    are all present with the recorded sizes. Checksums are verified when members are used."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"bundle {path} does not exist or is not a file")
    try:
        with zipfile.ZipFile(path) as zf:
            infos = {i.filename: i for i in zf.infolist()}
            if MANIFEST not in infos:
                raise BundleError(f"{path}: not a clon bundle (no {MANIFEST} in the zip)")
            raw = zf.read(MANIFEST)
    except BundleError:
        raise
    except zipfile.BadZipFile as exc:
        raise BundleError(f"{path}: not a zip file or truncated ({exc})") from exc
    except Exception as exc:  # damaged central directory, bad offsets, CRC errors ...
        raise BundleError(f"{path}: damaged bundle ({type(exc).__name__}: {exc})") from exc
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path}: {MANIFEST} is not valid JSON ({exc})") from exc
    if not isinstance(manifest, dict):
        raise BundleError(f"{path}: {MANIFEST} must be a JSON object, got {type(manifest).__name__}")
    schema = manifest.get("schema")
    if not isinstance(schema, int):
        raise BundleError(f"{path}: {MANIFEST} field 'schema' must be an integer, got {schema!r}")
    if schema > BUNDLE_SCHEMA:
        raise BundleError(f"{path}: bundle schema {schema} is newer than this clon reads ({BUNDLE_SCHEMA}); upgrade clon")
    members = manifest.get("members")
    if not isinstance(members, dict) or ARRAYS not in members:
        raise BundleError(f"{path}: {MANIFEST} field 'members' is missing or lacks {ARRAYS}")
    for name, meta in members.items():
        if not (isinstance(meta, dict) and isinstance(meta.get("sha256"), str) and isinstance(meta.get("size"), int)):
            raise BundleError(f"{path}: manifest entry for member {name!r} needs 'sha256' (str) and 'size' (int)")
        info = infos.get(name)
        if info is None:
            raise BundleError(f"{path}: member {name!r} listed in the manifest is missing from the zip (truncated?)")
        if info.file_size != meta["size"]:
            raise BundleError(f"{path}: member {name!r} has {info.file_size} bytes, manifest says {meta['size']}")
    extra = set(infos) - set(members) - {MANIFEST}
    if extra:
        raise BundleError(f"{path}: zip holds members not in the manifest: {', '.join(sorted(extra))}")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return Bundle(path=path, manifest=manifest, manifest_sha256=hashlib.sha256(raw).hexdigest(), cache_dir=cache)


def clear_cache(bundle: Bundle) -> None:
    shutil.rmtree(bundle.cache_dir / bundle.manifest_sha256[:24], ignore_errors=True)


def summary(bundle: Bundle) -> str:
    """Human-readable manifest summary for ``clon bundle inspect``."""
    m = bundle.manifest
    lines = [f"bundle {bundle.path} (schema {m.get('schema')}, clon {m.get('clon_version', '?')}, created {m.get('created', '?')})"]
    if bundle.random_weights:
        lines.append("WARNING: built from RANDOM weights - detections mean nothing, timings are real")
    for key, info in m.get("models", {}).items():
        lines.append(f"  model {key}: {info.get('source', '?')}{' (random weights)' if info.get('random_weights') else ''}")
    lines.append(f"  precision: {m.get('precision', '?')}")
    objs = m.get("objects", [])
    prompts = m.get("prompts", [])
    lines.append(f"  objects: {len(objs)}  prompts: {len(prompts)}")
    for o in objs:
        ph = [p["text"] for p in prompts if p.get("obj_id") == o.get("obj_id")]
        lines.append(f"    {o.get('obj_id'):>4} {o.get('name', '')}: {'; '.join(ph)}")
    gen = [p["text"] for p in prompts if p.get("obj_id") == -1]
    lines.append(f"    generic: {'; '.join(gen)}")
    c = m.get("cues", {})
    if c:
        lines.append(
            "  cues: s_dis={s_dis:.3f} e_app={e_app:.3f} g_dis={g_dis:.3f} -> w_sem={w_sem:.3f} w_app={w_app:.3f} w_geo={w_geo:.3f}".format(**c)
        )
    for g, outs in m.get("parity", {}).items():
        worst = max(outs.values()) if outs else float("nan")
        lines.append(f"  parity {g}: max abs err {worst:.2e} over {len(outs)} outputs")
    total = sum(v["size"] for v in bundle.members.values())
    lines.append(f"  members: {len(bundle.members)} ({total / 1e6:.1f} MB)")
    for name, meta in sorted(bundle.members.items()):
        lines.append(f"    {meta['size'] / 1e6:10.2f} MB  {name}")
    return "\n".join(lines)
