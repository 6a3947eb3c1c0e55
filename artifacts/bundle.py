"""The bundle: the ONE file that travels to the robot-side machine.

A ZIP container with stored (uncompressed) members, so ONNX graphs are extracted with one copy::

    manifest.json          the typed contract of ``clon.artifacts.manifest``: schema, versions, models
                           (+ random-weights flag), graphs and their signatures, preprocessing, objects,
                           prompts, cue weights and their inputs, parity, sha256 + size of every member
    arrays.safetensors     precomputed arrays (prompt text features, template descriptors, poses, ...)
    models/<graph>.onnx    ONNX graphs (+ external data files beside them, same relative names)
    tokenizer/tokenizer.json

Safe by construction: reading never executes code from the file (JSON + safetensors + ONNX only, no
pickle); member names are validated (one fixed folder level, no '..', absolute or drive paths,
backslashes or duplicates); every member must be stored, so no member decompresses to more than the
file holds; the manifest is size-capped and validated field by field; array shapes are checked against
the manifest from the safetensors header before any array is read. Every member is checked against its
sha256 before first use. Graphs are extracted to a content-addressed cache (``<cache>/<sha256>/``: the
folder comes from the member's hash, never from its name) and re-hashed every time a bundle is opened;
a part file left there by a killed extraction is removed on the next open. JSON (manifest, safetensors
header) is read strictly: a key given twice is refused, and every reader's failure, native ones
included, is a BundleError.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import stat
import struct
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clon.artifacts.manifest import (
    ARRAYS, MANIFEST, MAX_MANIFEST_BYTES, SALIENCY_LABEL, TEXT_LEN, BundleError, Manifest, Member, check_member_name,
    load_json_member, parse_manifest,
)
from clon.display import printable
from clon.errors import funnel_errors
from clon.fileio import PROCESS_START, DropBehindFile, atomic_output, file_sha256, process_start_time

__all__ = ["Bundle", "BundleError", "MemberCopy", "read_bundle", "write_bundle", "default_cache_dir", "clear_cache", "summary"]

_CHUNK = 1 << 22
_MAX_ARRAYS_HEADER = 1 << 20  # safetensors JSON header: a few KB for a bundle
_MAX_DIM = 1 << 40  # no array axis of a bundle comes near this; bounds what a crafted header can claim


def default_cache_dir() -> Path:
    return Path(os.environ.get("CLON_CACHE", Path.home() / ".cache" / "clon")) / "bundles"




@dataclass(frozen=True)
class MemberCopy:
    """A member written byte for byte from another bundle and checked against that bundle's sha256 while it is
    copied: carrying a graph over needs neither an extraction nor a separate hashing pass."""

    bundle: Path
    name: str
    sha256: str
    size: int


def write_bundle(path: str | os.PathLike, manifest: Manifest, files: dict[str, Path | MemberCopy],
                 arrays: dict[str, np.ndarray]) -> Path:
    """Write ``manifest`` + member ``files`` (a file, or a ``MemberCopy`` of another bundle's member) + ``arrays``
    as one bundle, atomically.

    The manifest's ``members`` are filled in here. A crash or a full disk leaves no file at ``path``
    (only a removed temp file), never a bundle that looks valid.
    """
    from safetensors.numpy import save_file

    path = Path(path)
    for name, src in files.items():
        check_member_name(name)
        if name in (MANIFEST, ARRAYS):
            raise BundleError(f"bundle member {name!r} is written by write_bundle itself")
        if not (isinstance(src, MemberCopy) or Path(src).is_file()):
            raise BundleError(f"bundle member {name!r}: source file {src} does not exist")
    members: dict[str, Member] = {}
    try:
        with atomic_output(path) as tmp:
            tmp_arrays = tmp.with_name(tmp.name + ".arrays")
            try:
                save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp_arrays))
                _check_written_arrays(tmp_arrays, manifest, str(path))
                sources = {ARRAYS: tmp_arrays, **files}
                with DropBehindFile(tmp) as out, zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED,
                                                                 allowZip64=True) as zf:
                    for name, src in sources.items():
                        with _open_source(src) as read, zf.open(name, "w", force_zip64=True) as fout:
                            members[name] = _copy_hashed(read, fout)
                        if isinstance(src, MemberCopy) and members[name] != Member(src.sha256, src.size):
                            raise BundleError(f"{src.bundle}: member {src.name!r} fails its sha256 check "
                                              "(tampered or damaged)")
                    final = Manifest(**{**manifest.__dict__, "members": members})
                    text = json.dumps(final.to_json(), indent=1, sort_keys=True, default=_json_default)
                    parse_manifest(json.loads(text), str(path))  # the writer never writes what the reader refuses
                    zf.writestr(MANIFEST, text)
            finally:
                tmp_arrays.unlink(missing_ok=True)
    except OSError as exc:
        raise BundleError(f"could not write bundle {path}: {exc}") from exc
    return path


@contextlib.contextmanager
def _open_source(src: Path | MemberCopy):
    """A source's chunk reader; a member of another bundle is read through zipfile, whose failures (a damaged
    header, a CRC mismatch) become one BundleError naming that bundle and member."""
    if not isinstance(src, MemberCopy):
        with open(src, "rb") as f:
            yield lambda: f.read(_CHUNK)
        return
    what = f"{src.bundle}: member {src.name!r} cannot be read"
    with contextlib.ExitStack() as stack:
        with funnel_errors(what, BundleError):
            zf = stack.enter_context(zipfile.ZipFile(src.bundle))
            fin = stack.enter_context(zf.open(src.name))

        def read() -> bytes:
            with funnel_errors(what, BundleError):
                return fin.read(_CHUNK)

        yield read


def _copy_hashed(read, fout) -> Member:
    h, size = hashlib.sha256(), 0
    for chunk in iter(read, b""):
        h.update(chunk)
        size += len(chunk)
        fout.write(chunk)
    return Member(h.hexdigest(), size)


def _check_written_arrays(arrays_file: Path, manifest: Manifest, where: str) -> None:
    """The reader's header checks on the arrays just written: the writer never writes what the reader refuses."""
    with open(arrays_file, "rb") as f:
        raw = f.read(_header_length(f.read(8), arrays_file.stat().st_size, where))
    check_array_header(_parse_array_header(raw, where), manifest, where)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"manifest value of type {type(obj).__name__} is not JSON serialisable")


# ----------------------------------------------------------------------------------------------------
# Arrays: shapes checked from the safetensors header before anything is read
# ----------------------------------------------------------------------------------------------------


def _header_length(prefix: bytes, size: int, where: str) -> int:
    """The JSON header length from the first 8 bytes of a safetensors file of ``size`` bytes, bounded."""
    if size < 8 or len(prefix) < 8:
        raise BundleError(f"{where}: {ARRAYS} is truncated ({size} bytes)")
    (n,) = struct.unpack("<Q", prefix[:8])
    if n > _MAX_ARRAYS_HEADER or 8 + n > size:
        raise BundleError(f"{where}: {ARRAYS} header of {n} bytes is larger than its limit or the file")
    return n


def _parse_array_header(raw: bytes, where: str) -> dict[str, dict]:
    header = load_json_member(raw, where, f"{ARRAYS} header")
    if not isinstance(header, dict):
        raise BundleError(f"{where}: {ARRAYS} header must be a JSON object")
    header.pop("__metadata__", None)
    for k, v in header.items():
        if not (isinstance(v, dict) and isinstance(v.get("shape"), list) and isinstance(v.get("dtype"), str)
                and all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= _MAX_DIM for d in v["shape"])):
            raise BundleError(f"{where}: {ARRAYS} entry {k!r} needs a dtype and a shape of integers in [0, {_MAX_DIM}]")
    return header


def array_header(data: bytes, where: str) -> dict[str, dict]:
    """The safetensors header ({name: {dtype, shape, data_offsets}}) of an in-memory file, checked."""
    n = _header_length(data[:8], len(data), where)
    return _parse_array_header(data[8 : 8 + n], where)


# name -> (allowed safetensors dtypes, shape spec); spec letters: C objects, V views, P prompts, L text
# length, N patches per crop; '*' any size; an int is exact
ARRAY_SPECS: dict[str, tuple[tuple[str, ...], tuple]] = {
    "template_cls": (("F32",), ("C", "V", "*")),
    "template_patches": (("F16", "F32"), ("C", "V", "N", "*")),
    "template_patch_valid": (("U8", "BOOL"), ("C", "V", "N")),
    "template_R": (("F64", "F32"), ("C", "V", 3, 3)),
    "template_t_mm": (("F64", "F32"), ("C", "V", 3)),
    "model_points_mm": (("F32", "F64"), ("C", "*", 3)),
    "bbox_size_mm": (("F64", "F32"), ("C", 3)),
    "diameter_mm": (("F64", "F32"), ("C",)),
    "prompt_features": (("F32",), ("P", "L", "*")),
    "prompt_mask": (("I64",), ("P", "L")),
}
_SAM3_ARRAYS = ("prompt_features", "prompt_mask")


def check_array_header(header: dict, manifest: Manifest, where: str) -> None:
    need = [k for k in ARRAY_SPECS if k not in _SAM3_ARRAYS or manifest.has_sam3]
    missing = [k for k in need if k not in header]
    if missing:
        raise BundleError(f"{where}: {ARRAYS} lacks {', '.join(missing)}")
    cls_shape = header["template_cls"]["shape"]
    if len(cls_shape) == 3 and cls_shape[1] < 1:
        raise BundleError(f"{where}: array 'template_cls' has shape {cls_shape}: 0 template views per object, "
                          "expected at least 1 (re-onboard the objects)")
    dims = {"C": len(manifest.objects), "P": len(manifest.prompts), "L": TEXT_LEN, "N": manifest.descriptor.grid ** 2,
            "V": cls_shape[1] if len(cls_shape) == 3 else -1}
    for name in need:
        dtypes, spec = ARRAY_SPECS[name]
        dtype, shape = header[name]["dtype"], header[name]["shape"]
        want = [d if isinstance(d, int) else dims.get(d, "*") for d in spec]
        ok = len(shape) == len(spec) and all(w == "*" or s == w for s, w in zip(shape, want))
        if name in ("template_cls", "template_patches", "model_points_mm", "prompt_features") and ok:
            ok = shape[-1 if name != "model_points_mm" else 1] >= 1
        if not ok:
            raise BundleError(f"{where}: array {name!r} has shape {shape}, expected {['any' if w == '*' else w for w in want]} "
                              f"(objects C={dims['C']}, prompts P={dims['P']}, patches N={dims['N']})")
        if dtype not in dtypes:
            raise BundleError(f"{where}: array {name!r} has dtype {dtype}, expected {' or '.join(dtypes)}")
    d_cls, d_patch = header["template_cls"]["shape"][-1], header["template_patches"]["shape"][-1]
    if d_cls != d_patch:
        raise BundleError(f"{where}: template_cls has {d_cls} channels but template_patches {d_patch}")
    if d_cls != manifest.descriptor_model.dim:
        raise BundleError(f"{where}: template descriptors (template_cls) have {d_cls} channels, manifest field "
                          f"'descriptor.dim' says the descriptor graph gives {manifest.descriptor_model.dim}")


# ----------------------------------------------------------------------------------------------------
# Extraction leftovers: ``<cache>/<sha>/.NAME.PID.ID.part`` of a writer killed mid-copy
# ----------------------------------------------------------------------------------------------------

_PART = re.compile(r"^\..+\.(?P<pid>[0-9]{1,10})\.[0-9]{1,20}\.part$")


def _writer_alive(pid: int, mtime: float) -> bool:
    """Whether process ``pid`` may still be writing a part file last written at ``mtime``: it exists and
    started before that write (a later process that got the PID again, e.g. PID 1 of every container
    run, is not its writer). Unknown start time counts as alive."""
    if pid <= 0:
        return False  # kill(0) would address our own process group
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by another user
    except (OSError, OverflowError):  # OverflowError: beyond pid_t, no such process
        return False
    start = process_start_time(pid)
    return start is None or start <= mtime + 1.0  # /proc start times have 1 s resolution


def remove_stale_parts(cache_dir: Path) -> list[Path]:
    """Delete extraction part files in ``cache_dir``'s graph folders whose writer is gone and that were
    last written before this process started (the ``clon.fileio.remove_stale_temps`` rule), so a
    live writer's file is never touched. A killed extraction would otherwise keep gigabytes forever."""
    removed: list[Path] = []
    try:
        folders = [e.path for e in os.scandir(cache_dir) if e.is_dir(follow_symlinks=False)]
    except OSError:
        return removed
    for folder in folders:
        try:
            entries = list(os.scandir(folder))
        except OSError:
            continue
        for e in entries:
            m = _PART.match(e.name)
            if m is None:
                continue
            try:
                st = e.stat(follow_symlinks=False)
                if (stat.S_ISREG(st.st_mode) and st.st_mtime < PROCESS_START
                        and not _writer_alive(int(m["pid"]), st.st_mtime)):
                    os.unlink(e.path)
                    removed.append(Path(e.path))
            except OSError:
                pass  # gone already (its writer finished or another cleaner was first), or not ours
    return removed


# ----------------------------------------------------------------------------------------------------
# The opened bundle
# ----------------------------------------------------------------------------------------------------


@dataclass
class Bundle:
    """An opened, validated bundle. Members are hash-verified on first use."""

    path: Path
    manifest: Manifest
    manifest_sha256: str
    cache_dir: Path
    raw_manifest: dict = field(default_factory=dict, repr=False)
    _arrays: dict | None = field(default=None, repr=False)
    _verified: dict = field(default_factory=dict, repr=False)
    _shapes: dict | None = field(default=None, repr=False)
    _cache_cleaned: bool = field(default=False, repr=False)

    @property
    def random_weights(self) -> bool:
        return self.manifest.random_weights

    @property
    def members(self) -> dict[str, Member]:
        return self.manifest.members

    def has(self, name: str) -> bool:
        return name in self.members

    def _require(self, name: str) -> Member:
        if name not in self.members:
            raise BundleError(f"{self.path}: bundle has no member {name!r} (members: {', '.join(sorted(self.members))})")
        return self.members[name]

    def member_copy(self, name: str) -> MemberCopy:
        """``name`` to be written into another bundle as it is (``write_bundle`` checks it while copying)."""
        meta = self._require(name)
        return MemberCopy(self.path, name, meta.sha256, meta.size)

    def member_bytes(self, name: str) -> bytes:
        """Read a member into memory and verify its checksum (for small members)."""
        meta = self._require(name)
        with funnel_errors(f"{self.path}: member {name!r} cannot be read", BundleError):  # zipfile raises many types
            with zipfile.ZipFile(self.path) as zf:
                data = zf.read(name)
        if len(data) != meta.size or hashlib.sha256(data).hexdigest() != meta.sha256:
            raise BundleError(f"{self.path}: member {name!r} fails its sha256 check (tampered or damaged)")
        return data

    def _cache_folder(self) -> Path:
        if self.cache_dir.exists() and not self.cache_dir.is_dir():
            raise BundleError(f"bundle cache {self.cache_dir} is not a folder (set CLON_CACHE to a writable folder)")
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BundleError(f"bundle cache {self.cache_dir} cannot be created ({exc.strerror or exc}); "
                              "set CLON_CACHE to a writable folder") from None
        if not os.access(self.cache_dir, os.W_OK | os.X_OK):
            raise BundleError(f"bundle cache {self.cache_dir} is not writable; set CLON_CACHE to a writable folder")
        if not self._cache_cleaned:
            remove_stale_parts(self.cache_dir)
            self._cache_cleaned = True
        return self.cache_dir

    def _extract(self, name: str, dest: Path) -> None:
        meta = self.members[name]
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.{id(self)}.part")  # the name remove_stale_parts reads
        done = False
        try:
            try:
                with _open_source(self.member_copy(name)) as read, DropBehindFile(tmp) as fout:
                    got = _copy_hashed(read, fout)
            except OSError as exc:
                raise BundleError(f"{self.path}: cannot extract member {name!r} to {dest.parent}: "
                                  f"{exc.strerror or exc}") from exc
            if got != meta:
                raise BundleError(f"{self.path}: member {name!r} fails its sha256 check (tampered or damaged)")
            try:
                os.replace(tmp, dest)
            except OSError as exc:
                raise BundleError(f"{self.path}: cannot extract member {name!r} to {dest.parent}: "
                                  f"{exc.strerror or exc}") from exc
            done = True
        finally:
            if not done:  # any failure, Ctrl-C included: only a killed process leaves a part file
                tmp.unlink(missing_ok=True)

    def _cached(self, name: str, folder_sha: str, verify: bool = False) -> Path:
        """``name``'s file in the content-addressed folder ``<cache>/<folder_sha>/``; extracted if absent,
        re-extracted (with a warning) if the cached copy does not match its sha256."""
        meta = self._require(name)
        dest = self._cache_folder() / folder_sha / name.rsplit("/", 1)[-1]
        if self._verified.get(dest) == meta.sha256 and not verify:
            return dest
        try:
            st = dest.lstat()  # one look: another process may be renaming its extraction into place
        except FileNotFoundError:
            st = None
        if st is not None and stat.S_ISLNK(st.st_mode):
            dest.unlink(missing_ok=True)  # never follow a link planted in the cache
        elif st is not None and stat.S_ISREG(st.st_mode):
            if st.st_size == meta.size and file_sha256(dest) == meta.sha256:
                self._verified[dest] = meta.sha256
                return dest
            print(f"clon: warning: cached {dest} does not match its sha256 in {self.path}; extracting it again",
                  file=sys.stderr)
        elif st is not None:
            raise BundleError(f"bundle cache entry {dest} is not a file; remove it")
        self._extract(name, dest)
        self._verified[dest] = meta.sha256
        return dest

    def member_path(self, name: str, verify: bool = False) -> Path:
        """Extract a member (verified) to the cache once and return its path there."""
        return self._cached(name, self._require(name).sha256, verify)

    def graph_path(self, graph: str, verify: bool = False) -> Path:
        """Path of an ONNX graph, with its external-data files extracted beside it (same folder)."""
        spec = self.manifest.graphs.get(graph)
        if spec is None:
            raise BundleError(f"{self.path}: bundle has no graph {graph!r} (graphs: {', '.join(self.manifest.graphs)})")
        folder = self._require(spec.member).sha256
        for extra in spec.external_data:
            self._cached(extra, folder, verify)
        return self._cached(spec.member, folder, verify)

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            from safetensors.numpy import load

            data = self.member_bytes(ARRAYS)
            check_array_header(array_header(data, str(self.path)), self.manifest, str(self.path))
            with funnel_errors(f"{self.path}: {ARRAYS} is not a valid safetensors file", BundleError):
                arrays = load(data)  # Rust reader: a panic there is a BaseException
            for k, a in arrays.items():
                if a.dtype.kind == "f" and not np.isfinite(a).all():
                    raise BundleError(f"{self.path}: array {k!r} holds NaN or infinite values")
            self._arrays = arrays
        return self._arrays

    def array_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shapes of the arrays from the safetensors header alone, checked against the manifest: what the
        graph checks need, without reading hundreds of MB of template descriptors. The member's sha256
        is verified when the arrays themselves are read (``arrays``)."""
        if self._arrays is not None:
            return {k: tuple(v.shape) for k, v in self._arrays.items()}
        if self._shapes is None:
            where = str(self.path)
            size = self._require(ARRAYS).size
            with funnel_errors(f"{where}: member {ARRAYS!r} cannot be read", BundleError):
                with zipfile.ZipFile(self.path) as zf, zf.open(ARRAYS) as f:
                    raw = f.read(_header_length(f.read(8), size, where))
            header = _parse_array_header(raw, where)
            check_array_header(header, self.manifest, where)
            self._shapes = {k: tuple(v["shape"]) for k, v in header.items()}
        return self._shapes

    def verify_all(self) -> None:
        """Hash every member and every cached extraction now (``clon bundle inspect --verify``)."""
        graph_members = set()
        for g in self.manifest.graphs:
            self.graph_path(g, verify=True)
            spec = self.manifest.graphs[g]
            graph_members.update((spec.member, *spec.external_data))
        for name in self.members:
            if name not in graph_members:
                self.member_bytes(name)
        _ = self.arrays


def _read_manifest_bytes(path: Path) -> tuple[bytes, dict[str, zipfile.ZipInfo]]:
    with funnel_errors(f"{path}: damaged bundle", BundleError):  # bad central directory, offsets, CRCs ...
        return _zip_manifest(path)


def _zip_manifest(path: Path) -> tuple[bytes, dict[str, zipfile.ZipInfo]]:
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            names = [i.filename for i in infos]
            dup = sorted({n for n in names if names.count(n) > 1})
            if dup:
                raise BundleError(f"{path}: zip holds duplicate members: {', '.join(dup)}")
            by_name = {i.filename: i for i in infos}
            for i in infos:
                check_member_name(i.filename)
                if i.compress_type != zipfile.ZIP_STORED:
                    raise BundleError(f"{path}: member {i.filename!r} is compressed; bundle members must be stored")
            info = by_name.get(MANIFEST)
            if info is None:
                raise BundleError(f"{path}: not a clon bundle (no {MANIFEST} in the zip)")
            if info.file_size > MAX_MANIFEST_BYTES:
                raise BundleError(f"{path}: {MANIFEST} of {info.file_size} bytes exceeds the limit of {MAX_MANIFEST_BYTES}")
            raw = zf.read(MANIFEST)
    except zipfile.BadZipFile as exc:
        raise BundleError(f"{path}: not a zip file or truncated ({exc})") from exc
    return raw, by_name


def read_bundle(path: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> Bundle:
    """Open a bundle: a zip of validated member names holding a manifest that passes the typed reader,
    whose members are all present with the recorded sizes. Checksums are verified when members are used."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"bundle {path} does not exist or is not a file")
    raw, infos = _read_manifest_bytes(path)
    obj = load_json_member(raw, str(path), MANIFEST)
    manifest = parse_manifest(obj, str(path))
    for name, meta in manifest.members.items():
        info = infos.get(name)
        if info is None:
            raise BundleError(f"{path}: member {name!r} listed in the manifest is missing from the zip (truncated?)")
        if info.file_size != meta.size:
            raise BundleError(f"{path}: member {name!r} has {info.file_size} bytes, manifest says {meta.size}")
    extra = set(infos) - set(manifest.members) - {MANIFEST}
    if extra:
        raise BundleError(f"{path}: zip holds members not in the manifest: {', '.join(sorted(extra))}")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return Bundle(path=path, manifest=manifest, manifest_sha256=hashlib.sha256(raw).hexdigest(), cache_dir=cache,
                  raw_manifest=obj)


def clear_cache(bundle: Bundle) -> None:
    """Remove this bundle's extracted graphs (other bundles sharing a graph extract it again)."""
    for spec in bundle.manifest.graphs.values():
        shutil.rmtree(bundle.cache_dir / bundle.members[spec.member].sha256, ignore_errors=True)


def summary(bundle: Bundle) -> str:
    """Human-readable manifest summary for ``clon bundle inspect``."""
    m, q = bundle.manifest, printable  # every text from the file is escaped: it could redraw the warning
    lines = [f"bundle {q(bundle.path, 1000)} (schema {m.schema}, clon {q(m.clon_version)}, created {q(m.created)})"]
    if bundle.random_weights:
        lines.append("WARNING: built from RANDOM weights - detections mean nothing, timings are real")
    for key, info in m.models.items():
        lines.append(f"  model {q(key)}: {q(info.get('source', '?'))}{' (random weights)' if info.get('random_weights') else ''}")
        if info.get("provenance"):
            lines.append(f"    {q(str(info['provenance']), 300)}")
    sources = ["SAM 3"] * m.has_sam3 + [f"U²-Net ({SALIENCY_LABEL})"] * m.has_saliency
    lines.append(f"  proposals: {' + '.join(sources) or 'none in the bundle (an injected proposal source only)'}")
    lines.append(f"  precision: {m.precision}")
    lines.append(f"  objects: {len(m.objects)}  prompts: {len(m.prompts)}")
    for o in m.objects:
        ph = [q(p.text) for p in m.prompts if p.obj_id == o.obj_id]
        lines.append(f"    {o.obj_id:>4} {q(o.name)}: {'; '.join(ph)}")
    lines.append(f"    generic: {'; '.join(q(p.text) for p in m.prompts if p.obj_id < 0)}")
    c = m.cues
    lines.append(f"  cues: s_dis={c.s_dis:.3f} e_app={c.e_app:.3f} g_dis={c.g_dis:.3f} -> "
                 f"w_sem={c.w_sem:.3f} w_app={c.w_app:.3f} w_geo={c.w_geo:.3f}")
    for g, outs in m.parity.items():
        worst = max(outs.values()) if outs else float("nan")
        lines.append(f"  parity {q(g)}: max abs err {worst:.2e} over {len(outs)} outputs")
    total = sum(v.size for v in bundle.members.values())
    lines.append(f"  members: {len(bundle.members)} ({total / 1e6:.1f} MB)")
    for name, meta in sorted(bundle.members.items()):
        lines.append(f"    {meta.size / 1e6:10.2f} MB  {name}")
    return "\n".join(lines)
