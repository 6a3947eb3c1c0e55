"""An object's mesh as a MuJoCo body: the rendered mesh, convex collision parts that match it, a mass from its volume.

MuJoCo collides every mesh geom through its convex hull (MuJoCo docs, "Collision detection": "mesh geoms are
treated as their convex hulls"), so a concave object needs its collision body split into convex pieces:
V-HACD (Mamou and Ghorbel 2009, the approximate convex decomposition pybullet ships as ``pybullet.vhacd``)
splits the very mesh that is rendered, each piece becoming one invisible collision geom. The visual geom is
that mesh itself (no contacts, no mass), so what the camera and depth see is what the jaws touch. V-HACD's
pieces are checked against the mesh (``excess_fraction``: how much of them is the mesh's empty space) and a poor
decomposition, such as a thin wall's pieces filling a mug's inside, is redone on a finer voxel grid.

Mass = density x volume: the mesh's own volume when it is closed (watertight), else the volume of the convex
pieces, which MuJoCo computes; ``DEFAULT_DENSITY`` is a light plastic or wood (500 kg/m^3) unless stated.
Objects stand with their model frame's +z up (the BOP convention for ``models/obj_XXXXXX.ply``) unless the
object names another axis.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clon.display import printable
from clon.errors import ClonError
from clon.fileio import loads_json_strict

DEFAULT_DENSITY = 500.0  # kg/m^3
MAX_DENSITY = 25000.0  # kg/m^3, beyond osmium: a typo
# V-HACD settings: 5e4 voxels resolve a 3 cm feature of a 10 cm object; 32 vertices per piece keep MuJoCo's
# per-geom convex collision fast.
VHACD_RESOLUTION = 50000
VHACD_MAX_VERTICES = 32
# A decomposition is poor when more than this fraction of its pieces' volume is empty space of the mesh (a thin
# wall's quarter-ring pieces fill a mug's inside along chords): V-HACD runs again on a 4x finer voxel grid, whose
# pieces are kept only when they cut that empty fraction by at least ``VHACD_MIN_GAIN``.
POOR_EXCESS = 1.0 / 3.0
VHACD_FINE_RESOLUTION = 200000
VHACD_MIN_GAIN = 0.2
EXCESS_SAMPLES = 1000  # points sampled in the pieces: +-1.5 % standard error on the fraction
MAX_MESH_FACES = 500_000  # a larger mesh slows every render and the decomposition: refused
UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")


class ObjectMeshError(ClonError):
    """An object's mesh is missing, unreadable or degenerate."""


@dataclass(frozen=True)
class MeshBody:
    """One object ready for the scene: the rendered mesh and its convex collision pieces (m, table-up frame,
    origin at the mesh's box centre), its colour and the volume its mass comes from."""

    name: str
    vertices: np.ndarray  # [N,3] m
    faces: np.ndarray  # [F,3] int
    parts: tuple[np.ndarray, ...]  # convex pieces, vertices [n,3] m (MuJoCo takes each one's hull)
    rgba: tuple[float, float, float, float]
    volume_m3: float | None  # the mesh's own volume when it is closed, else None (the pieces' volume is used)

    def bounds(self) -> np.ndarray:
        return np.stack([self.vertices.min(0), self.vertices.max(0)])


def up_rotation(up: str) -> np.ndarray:
    """The rotation that turns model axis ``up`` to +z (a proper rotation: det +1)."""
    if up not in UP_AXES:
        raise ObjectMeshError(f"up axis {up!r}: expected one of {', '.join(UP_AXES)}")
    sign, axis = (1.0 if up[0] == "+" else -1.0), "xyz".index(up[1])
    if axis == 2:
        return np.diag([1.0, sign, sign])  # -z: half a turn about x
    r = np.zeros((3, 3))
    # x up: (x, y, z) -> (y, z, x) cyclic; y up: (x, y, z) -> (z, x, y) cyclic; a negative axis flips one more
    r[2, axis] = sign
    r[0, (axis + 1) % 3] = 1.0
    r[1, (axis + 2) % 3] = sign
    return r


def parse_obj_parts(text: str) -> list[np.ndarray]:
    """The vertices of each ``o`` block of a Wavefront OBJ (V-HACD writes one block per convex piece)."""
    parts: list[list[list[float]]] = []
    for line in text.splitlines():
        if line.startswith("o "):
            parts.append([])
        elif line.startswith("v "):
            if not parts:
                parts.append([])
            parts[-1].append([float(v) for v in line.split()[1:4]])
    return [np.asarray(p, float) for p in parts if len(p) >= 4]


@contextlib.contextmanager
def _quiet_stdout():
    """V-HACD prints its progress from C to file descriptor 1: send it to /dev/null for the call."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def convex_parts(vertices: np.ndarray, faces: np.ndarray, resolution: int = VHACD_RESOLUTION) -> list[np.ndarray]:
    """V-HACD's convex pieces of a triangle mesh (m); a convex mesh comes back as one piece."""
    try:
        import pybullet
    except ImportError:
        raise ObjectMeshError("convex decomposition needs pybullet (pip install pybullet): its V-HACD") from None
    with tempfile.TemporaryDirectory(prefix="clon-vhacd-") as tmp:
        src, out, log = (str(Path(tmp) / n) for n in ("in.obj", "out.obj", "log.txt"))
        with open(src, "w") as f:
            f.writelines(f"v {x:.7f} {y:.7f} {z:.7f}\n" for x, y, z in vertices)
            f.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
        with _quiet_stdout():
            pybullet.vhacd(src, out, log, resolution=resolution, maxNumVerticesPerCH=VHACD_MAX_VERTICES)
        parts = parse_obj_parts(Path(out).read_text()) if Path(out).is_file() else []
    if not parts:
        raise ObjectMeshError("V-HACD returned no convex piece (a flat or empty mesh?)")
    return parts


def hull_planes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The half-spaces ``n . x <= d`` of a small point set's convex hull (every vertex triple whose plane has all
    points on one side), with no qhull: V-HACD pieces have at most ``VHACD_MAX_VERTICES`` vertices."""
    p = np.asarray(points, float)
    i, j, k = np.array(list(itertools.combinations(range(len(p)), 3))).T
    n = np.cross(p[j] - p[i], p[k] - p[i])
    length = np.linalg.norm(n, axis=1)
    keep = length > 1e-12 * max(float(np.ptp(p, 0).max()), 1e-9) ** 2
    n, a = n[keep] / length[keep, None], p[i[keep]]
    d = np.einsum("ij,ij->i", n, a)
    side = p @ n.T - d  # [points, planes]
    tol = 1e-7 * max(float(np.ptp(p, 0).max()), 1e-9)
    below, above = (side <= tol).all(0), (side >= -tol).all(0)
    return np.concatenate([n[below], -n[above]]), np.concatenate([d[below], -d[above]])


def inside_pieces(points: np.ndarray, parts) -> np.ndarray:
    """Which points lie in some piece's convex hull (what MuJoCo collides)."""
    q = np.asarray(points, float)
    inside = np.zeros(len(q), bool)
    for part in parts:
        n, d = hull_planes(part)
        inside |= (q @ n.T <= d + 1e-9).all(1)
    return inside


def inside_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, closed: bool) -> np.ndarray:
    """Which points lie inside the mesh: crossings of a +z ray (odd = inside) when it is closed, else the
    generalised winding number >= 1/2 (Jacobson et al. 2013, robust to holes), per point to bound memory."""
    tri = np.asarray(vertices, float)[np.asarray(faces)]
    out = np.zeros(len(points), bool)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    lo, hi = tri[:, :, :2].min(1), tri[:, :, :2].max(1)
    for i, p in enumerate(np.asarray(points, float)):
        if not closed:
            r = tri - p
            la, lb, lc = np.linalg.norm(r, axis=2).T
            a, b, c = r[:, 0], r[:, 1], r[:, 2]
            det = np.einsum("ij,ij->i", a, np.cross(b, c))
            dot = la * lb * lc + (a * b).sum(1) * lc + (b * c).sum(1) * la + (c * a).sum(1) * lb
            out[i] = abs(np.arctan2(det, dot).sum()) / (2 * np.pi) >= 0.5
            continue
        m = (np.abs(den) > 1e-18) & np.all(lo <= p[:2], 1) & np.all(hi >= p[:2], 1)
        d = p[:2] - tri[m, 0, :2]
        u = (d[:, 0] * e2[m, 1] - d[:, 1] * e2[m, 0]) / den[m]
        w = (e1[m, 0] * d[:, 1] - e1[m, 1] * d[:, 0]) / den[m]
        z = tri[m, 0, 2] + u * e1[m, 2] + w * e2[m, 2]
        out[i] = int(np.sum((u >= 0) & (w >= 0) & (u + w <= 1) & (z > p[2]))) % 2 == 1
    return out


def excess_fraction(parts, vertices: np.ndarray, faces: np.ndarray, closed: bool,
                    n: int = EXCESS_SAMPLES, seed: int = 0) -> float:
    """The decomposition's infidelity: the fraction of points drawn uniformly in the pieces' hulls that lie
    outside the mesh (0 = the pieces are the mesh; a convex piece over a concavity leaves empty space solid)."""
    rng = np.random.default_rng(seed)
    lo, hi = vertices.min(0), vertices.max(0)
    drawn: list[np.ndarray] = []
    for _ in range(200):  # bounded: the pieces fill at least ~1/40 of their box
        q = rng.uniform(lo, hi, (20000, 3))
        drawn.append(q[inside_pieces(q, parts)])
        if sum(len(x) for x in drawn) >= n:
            break
    q = np.concatenate(drawn)[:n]
    return float(np.mean(~inside_mesh(q, vertices, faces, closed))) if len(q) else 1.0


def faithful_parts(vertices: np.ndarray, faces: np.ndarray, closed: bool) -> list[np.ndarray]:
    """V-HACD's pieces, decomposed again on a finer grid where they are poor (``POOR_EXCESS``) and the finer
    pieces are clearly better (``VHACD_MIN_GAIN``): a faithful decomposition is kept as it is."""
    parts = convex_parts(vertices, faces)
    coarse = excess_fraction(parts, vertices, faces, closed)
    if coarse <= POOR_EXCESS:
        return parts
    fine_parts = convex_parts(vertices, faces, VHACD_FINE_RESOLUTION)
    fine = excess_fraction(fine_parts, vertices, faces, closed)
    return fine_parts if fine <= (1.0 - VHACD_MIN_GAIN) * coarse else parts


def _mean_rgba(mesh, default) -> tuple[float, float, float, float]:
    """The mean of the mesh's vertex colours (BOP PLYs carry them), else ``default``."""
    colours = getattr(mesh.visual, "vertex_colors", None) if getattr(mesh.visual, "kind", None) == "vertex" else None
    if colours is None or len(colours) == 0:
        return tuple(float(c) for c in default)
    c = np.asarray(colours, float)[:, :3].mean(0) / 255.0
    return (float(c[0]), float(c[1]), float(c[2]), 1.0)


_CACHE: dict[tuple, MeshBody] = {}


def load_mesh_body(name: str, path: str | Path, scale: float, up: str = "+z",
                   rgba=(0.6, 0.6, 0.6, 1.0)) -> MeshBody:
    """The mesh file at ``path`` (any format trimesh reads: PLY, OBJ, STL, ...) times ``scale`` (to metres),
    turned so ``up`` points up and centred on its box; decomposed once per file content (cached)."""
    import trimesh

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ObjectMeshError(f"{printable(str(path))}: cannot read the mesh of {printable(name)!r}: "
                              f"{exc.strerror or exc}") from None
    key = (hashlib.sha256(data).hexdigest(), float(scale), up, tuple(rgba))
    if key in _CACHE:
        return _CACHE[key] if _CACHE[key].name == name else _renamed(_CACHE[key], name)
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds on a damaged file: one line naming it
        raise ObjectMeshError(f"{printable(str(path))}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ObjectMeshError(f"{printable(str(path))}: no triangles in the mesh of {printable(name)!r}")
    if len(mesh.faces) > MAX_MESH_FACES:
        raise ObjectMeshError(f"{printable(str(path))}: {len(mesh.faces)} triangles, at most {MAX_MESH_FACES} "
                              "(decimate it first)")
    v = np.asarray(mesh.vertices, float) * scale @ up_rotation(up).T
    v -= (v.min(0) + v.max(0)) / 2
    extent = v.max(0) - v.min(0)
    if not np.all(np.isfinite(v)) or extent.min() < 1e-3 or extent.max() > 1.0:
        raise ObjectMeshError(f"{printable(str(path))}: the mesh of {printable(name)!r} spans "
                              f"{np.round(extent * 1000, 1).tolist()} mm after scale {scale}: expected 1 mm .. 1 m "
                              "per side (BOP models are in mm: scale 0.001)")
    faces = np.asarray(mesh.faces, np.int64)
    volume = abs(float(mesh.volume)) * scale**3 if mesh.is_watertight else None
    body = MeshBody(name, v, faces, tuple(faithful_parts(v, faces, volume is not None)), _mean_rgba(mesh, rgba), volume)
    _CACHE[key] = body
    return body


def _renamed(body: MeshBody, name: str) -> MeshBody:
    return MeshBody(name, body.vertices, body.faces, body.parts, body.rgba, body.volume_m3)


def set_meshes(set_dir: str | Path) -> dict[str, Path]:
    """Object name -> mesh file of an onboarded object set: ``SET/models/obj_XXXXXX.ply`` (BOP, mm), named by
    the set's manifest (or the ``name`` fields of ``models/models_info.json`` without one)."""
    set_dir = Path(set_dir)
    models = set_dir / "models"
    if not models.is_dir():
        raise ObjectMeshError(f"{printable(str(set_dir))}: no models/ folder (BOP obj_XXXXXX.ply meshes); onboard "
                              "the objects again with `clon onboard` to write it")
    names: dict[int, str] = {}
    for file, field in ((set_dir / "manifest.json", "objects"), (models / "models_info.json", None)):
        if names or not file.is_file():
            continue
        try:
            doc = loads_json_strict(file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ObjectMeshError(f"{printable(str(file))}: not readable JSON ({exc})") from None
        if field:
            entries = doc.get(field, []) if isinstance(doc, dict) else []
            names = {int(o["obj_id"]): str(o["name"]) for o in entries if isinstance(o, dict) and "obj_id" in o and "name" in o}
        elif isinstance(doc, dict):
            names = {int(k): str(d["name"]) for k, d in doc.items() if str(k).isdigit() and isinstance(d, dict) and "name" in d}
    out: dict[str, Path] = {}
    for obj_id, name in sorted(names.items()):
        ply = models / f"obj_{obj_id:06d}.ply"
        if ply.is_file():
            out[name] = ply
    if not out:
        raise ObjectMeshError(f"{printable(str(models))}: no named obj_XXXXXX.ply (names come from the set's "
                              "manifest.json or models_info.json)")
    return out


__all__ = ["MeshBody", "ObjectMeshError", "DEFAULT_DENSITY", "MAX_DENSITY", "UP_AXES", "load_mesh_body", "set_meshes",
           "convex_parts", "parse_obj_parts", "up_rotation",
           "hull_planes", "inside_pieces", "inside_mesh", "excess_fraction", "faithful_parts"]
