"""Headless RGB-D rendering with pyrender (EGL, OSMesa fallback), in OpenCV camera convention.

Two layers:

* :class:`SceneRenderer` — a general renderer for one camera (width, height, K): any number of meshes,
  each with its own 4x4 model->camera pose in millimetres, returning RGB, metric depth (mm) and an
  instance-index map; optional per-object full-silhouette masks (for amodal ground truth) and a
  background colour or image. ``clon.benchmarks.synth`` reuses it for cluttered scenes.
* :func:`render_templates` — the 42 onboarding templates of one object (CNOS convention: icosphere
  level-1 viewpoints over the full sphere, camera looking at the model origin = 3D box centre).

Conventions: the world frame of the pyrender scene IS the OpenCV camera frame (x right, y down,
z forward), so object poses are used as given and the GL camera sits at the origin rotated by
diag(1, -1, -1). pyrender hard-codes 4x MSAA; we turn it off (about 3x faster on llvmpipe and masks
become exact pixel-centre coverage, so depth > 0 == mask without blended edges).
"""

from __future__ import annotations

import ctypes.util
import os
import time
from dataclasses import dataclass

import numpy as np

from clon.artifacts.object_set import Templates
from clon.errors import ClonError

# LINEMOD intrinsics at 640 x 480, the ones CNOS renders its templates with (CNOS, src/poses/pyrender.py).
LINEMOD_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
TEMPLATE_WIDTH = 640
TEMPLATE_HEIGHT = 480
# Camera distance rule: d = DISTANCE_PER_DIAMETER * diameter. At d = 2 x diameter the bounding sphere
# of radius diameter/2 projects to ~300 px of the 480 px image height with LINEMOD intrinsics, and even
# a point 0.62 x diameter from the box centre (the worst case for a box-centred model) stays in view.
DISTANCE_PER_DIAMETER = 2.0
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # GL camera pose expressed in the OpenCV camera frame


class RenderBackendError(ClonError):
    """Neither EGL nor OSMesa could create an OpenGL context."""


class RenderInputError(ClonError):
    """A mesh, pose or camera given to the renderer is unusable."""


_PLATFORM: str | None = None


def _select_platform() -> str:
    """Pick the headless GL platform before pyrender (PyOpenGL) is imported: EGL, else OSMesa.

    A user-set ``PYOPENGL_PLATFORM`` is respected. PyOpenGL binds its platform at first import, so
    the fallback is decided by probing the libraries, not by retrying after a failed import.
    """
    global _PLATFORM
    if _PLATFORM is not None:
        return _PLATFORM

    requested = os.environ.get("PYOPENGL_PLATFORM")
    if requested:
        _PLATFORM = requested
        return requested
    if ctypes.util.find_library("EGL"):
        _PLATFORM = "egl"
    elif ctypes.util.find_library("OSMesa"):
        _PLATFORM = "osmesa"
    else:
        raise RenderBackendError(
            "no headless OpenGL found: need libEGL (Mesa EGL, e.g. apt install libegl1 libgl1-mesa-dri) "
            "or libOSMesa (apt install libosmesa6); got neither"
        )
    os.environ["PYOPENGL_PLATFORM"] = _PLATFORM
    return _PLATFORM


_MSAA_SAMPLES = 0


def _import_pyrender(msaa: bool = False):
    """Import pyrender on the chosen platform and patch its hard-coded 4x MSAA to ``msaa``."""
    global _MSAA_SAMPLES
    _select_platform()
    try:
        import pyrender
        import pyrender.renderer as prr
    except Exception as exc:  # ImportError, or PyOpenGL failing to load the platform library
        raise RenderBackendError(f"pyrender could not be imported on PYOPENGL_PLATFORM={_PLATFORM}: {exc}") from exc
    _MSAA_SAMPLES = 4 if msaa else 0
    if not getattr(prr, "_clon_msaa_patched", False):
        original = prr.glRenderbufferStorageMultisample

        def storage_multisample(target, samples, internalformat, width, height):
            return original(target, _MSAA_SAMPLES, internalformat, width, height)

        prr.glRenderbufferStorageMultisample = storage_multisample
        prr._clon_msaa_patched = True
    return pyrender


def _as_pyrender_mesh(pyrender, obj):
    """Accept a trimesh.Trimesh (vertex colours or texture) or a ready pyrender.Mesh."""
    if isinstance(obj, pyrender.Mesh):
        return obj
    import trimesh

    if isinstance(obj, trimesh.Trimesh):
        if len(obj.faces) == 0:
            raise RenderInputError("cannot render a mesh with no faces")
        return pyrender.Mesh.from_trimesh(obj, smooth=False)
    raise RenderInputError(f"render: objects must be trimesh.Trimesh or pyrender.Mesh, got {type(obj).__name__}")


def _bounds_of(obj) -> np.ndarray:
    return np.asarray(obj.bounds, dtype=np.float64)


@dataclass
class RenderResult:
    rgb: np.ndarray  # uint8 [H,W,3]
    depth_mm: np.ndarray  # float32 [H,W], 0 = nothing
    instance: np.ndarray  # int32 [H,W], index into the objects list, -1 = background


class SceneRenderer:
    """One OpenCV pinhole camera (``width`` x ``height``, ``K``); renders lists of posed meshes.

    Units are whatever the meshes and translations use (clon: millimetres); ``znear``/``zfar`` in the
    same unit, or ``None`` to fit them to the posed objects per call. Reuse one renderer for many
    renders: the GL context and framebuffers are created once.
    """

    def __init__(self, width: int, height: int, K, znear: float | None = None, zfar: float | None = None,
                 msaa: bool = False):
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise RenderInputError(f"SceneRenderer: K must be a finite 3x3 matrix with fx, fy > 0, got {K.tolist()}")
        if width <= 0 or height <= 0:
            raise RenderInputError(f"SceneRenderer: image size must be positive, got {width}x{height}")
        self.width, self.height, self.K = int(width), int(height), K
        self.znear, self.zfar = znear, zfar
        self._pyrender = _import_pyrender(msaa)
        try:
            self._renderer = self._pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as exc:
            raise RenderBackendError(
                f"could not create an offscreen OpenGL context on PYOPENGL_PLATFORM={_PLATFORM}: {exc}. "
                "Install Mesa EGL (libegl1 libgl1-mesa-dri) or OSMesa (libosmesa6), or set PYOPENGL_PLATFORM."
            ) from exc
        self._mesh_cache: dict[int, object] = {}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def clear_cache(self) -> None:
        """Forget converted meshes (call between objects in long runs to free their memory)."""
        self._mesh_cache.clear()

    def _mesh(self, obj):
        key = id(obj)
        if key not in self._mesh_cache:
            self._mesh_cache[key] = (obj, _as_pyrender_mesh(self._pyrender, obj))  # keep obj alive for id()
        return self._mesh_cache[key][1]

    def _near_far(self, objects) -> tuple[float, float]:
        if self.znear is not None and self.zfar is not None:
            return float(self.znear), float(self.zfar)
        zmin, zmax = np.inf, 0.0
        for obj, pose in objects:
            b = _bounds_of(obj)
            corners = np.array([[x, y, z] for x in b[:, 0] for y in b[:, 1] for z in b[:, 2]])
            z = corners @ pose[:3, :3].T[:, 2] + pose[2, 3]
            zmin, zmax = min(zmin, float(z.min())), max(zmax, float(z.max()))
        span = max(zmax - zmin, 1e-3)
        znear = self.znear if self.znear is not None else max(zmin - 0.1 * span, 1e-3 * max(zmax, 1.0))
        zfar = self.zfar if self.zfar is not None else zmax + 0.1 * span + 1e-3
        return float(znear), float(zfar)

    def _scene(self, objects, ambient: float, light_intensity: float, znear: float, zfar: float):
        pr = self._pyrender
        scene = pr.Scene(bg_color=np.zeros(4), ambient_light=np.full(3, ambient))
        nodes = []
        for obj, pose in objects:
            nodes.append(scene.add(self._mesh(obj), pose=pose))
        K = self.K
        # GL samples pixel i at window coordinate i + 0.5, OpenCV puts pixel centres at integers:
        # shifting the principal point by half a pixel makes the image exactly OpenCV-convention.
        cam = pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=znear, zfar=zfar)
        scene.add(cam, pose=CV_TO_GL)
        if light_intensity > 0:
            scene.add(pr.DirectionalLight(color=np.ones(3), intensity=light_intensity), pose=CV_TO_GL)
        return scene, nodes

    @staticmethod
    def _check(objects):
        checked = []
        for i, item in enumerate(objects):
            try:
                obj, pose = item
            except (TypeError, ValueError):
                raise RenderInputError(f"render: objects[{i}] must be a (mesh, 4x4 pose) pair") from None
            if not hasattr(obj, "bounds"):
                raise RenderInputError(f"render: objects[{i}] must be a trimesh.Trimesh or pyrender.Mesh, got {type(obj).__name__}")
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
                raise RenderInputError(f"render: objects[{i}] pose must be a finite 4x4 matrix, got shape {pose.shape}")
            checked.append((obj, pose))
        return checked

    def render(self, objects, ambient: float = 0.35, light_intensity: float = 3.0, background=None,
               with_instances: bool = True) -> RenderResult:
        """Render posed meshes: ``objects`` = [(mesh, 4x4 model->camera pose)], OpenCV convention.

        ``background``: None (black), an RGB triple (0-255) or a uint8 [H,W,3] image, composited where
        no object is hit. The instance map comes from per-pixel depth tests against each object's own
        depth (one extra depth-only pass per object when there are several); ``with_instances=False``
        skips it (the map is then the plain foreground mask, 0 / -1).
        """
        objects = self._check(objects)
        rgb = np.zeros((self.height, self.width, 3), np.uint8)
        depth = np.zeros((self.height, self.width), np.float32)
        instance = np.full((self.height, self.width), -1, np.int32)
        if objects:
            znear, zfar = self._near_far(objects)
            scene, _ = self._scene(objects, ambient, light_intensity, znear, zfar)
            color, depth = self._renderer.render(scene)
            rgb = np.ascontiguousarray(color[..., :3])
            depth = np.ascontiguousarray(depth, dtype=np.float32)
            fg = depth > 0
            if len(objects) == 1 or not with_instances:
                instance[fg] = 0
            else:
                own = self.silhouette_depths(objects, znear, zfar)
                # the visible object at a pixel is the one whose own depth equals the scene depth
                err = np.where(own > 0, np.abs(own - depth[None]), np.inf)
                best = np.argmin(err, axis=0)
                instance[fg] = best[fg]
        if background is not None:
            bg = np.asarray(background)
            fg = depth > 0
            if bg.shape == (3,):
                rgb[~fg] = bg.astype(np.uint8)
            elif bg.shape == (self.height, self.width, 3):
                rgb[~fg] = bg.astype(np.uint8)[~fg]
            else:
                raise RenderInputError(f"render: background must be an RGB triple or [{self.height},{self.width},3], got {bg.shape}")
        return RenderResult(rgb, depth, instance)

    def silhouette_depths(self, objects, znear: float | None = None, zfar: float | None = None) -> np.ndarray:
        """Each object rendered alone (depth only): float32 [N,H,W]; ``> 0`` is its full silhouette."""
        objects = self._check(objects)
        if znear is None or zfar is None:
            znear, zfar = self._near_far(objects)
        pr = self._pyrender
        out = np.zeros((len(objects), self.height, self.width), np.float32)
        for i, item in enumerate(objects):
            scene, _ = self._scene([item], 0.0, 0.0, znear, zfar)
            out[i] = self._renderer.render(scene, flags=pr.RenderFlags.DEPTH_ONLY)
        return out


# ----------------------------------------------------------------------------------------------
# Templates


def icosphere_viewpoints(level: int = 1) -> np.ndarray:
    """Unit view directions (object centre -> camera) on an icosphere: 42 for level 1 (CNOS)."""
    import trimesh

    v = np.asarray(trimesh.creation.icosphere(subdivisions=level, radius=1.0).vertices, dtype=np.float64)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def look_at_pose(direction: np.ndarray, distance: float, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Model->camera 4x4 (OpenCV) for a camera at ``distance * direction`` looking at the model origin.

    The image "up" (-y_cam) follows the model's +z axis ("up" for BOP models lying on a table);
    for views straight along z, +y is used instead.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    up = np.asarray(up, dtype=np.float64)
    if abs(float(np.dot(d, up))) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    z = -d  # camera looks towards the origin
    x = np.cross(z, up)  # with y = cross(z, x) pointing down the image, -y ~ up
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in model coordinates -> model->camera rotation
    cam_centre = d * distance
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ cam_centre
    return T


def template_poses(diameter_mm: float, distance_mm: float | None = None, level: int = 1) -> np.ndarray:
    """[V,4,4] model->camera poses of the template views (distance rule in DISTANCE_PER_DIAMETER)."""
    if not (np.isfinite(diameter_mm) and diameter_mm > 0):
        raise RenderInputError(f"template_poses: diameter must be a positive number of mm, got {diameter_mm}")
    dist = float(distance_mm) if distance_mm else DISTANCE_PER_DIAMETER * float(diameter_mm)
    return np.stack([look_at_pose(d, dist) for d in icosphere_viewpoints(level)])


@dataclass
class TemplateTiming:
    n_views: int
    seconds: float


def render_templates(mesh, diameter_mm: float, renderer: SceneRenderer | None = None,
                     distance_mm: float | None = None, width: int = TEMPLATE_WIDTH,
                     height: int = TEMPLATE_HEIGHT, K=None, centre_mm=None, timing: list | None = None) -> Templates:
    """The N_T = 42 RGB-D templates of one mesh (mm), black background, full sphere of views.

    The cameras look at ``centre_mm`` (default: the mesh's 3D box centre; for BOP models that is the
    origin). Stored poses map the mesh's own model frame to the camera. ``renderer`` may be shared
    across objects (same size/K); ``timing``, if a list, receives a :class:`TemplateTiming`.
    """
    K = LINEMOD_K if K is None else np.asarray(K, dtype=np.float64)
    own = renderer is None
    if own:
        renderer = SceneRenderer(width, height, K)
    else:
        width, height, K = renderer.width, renderer.height, renderer.K
    poses = template_poses(diameter_mm, distance_mm)
    centre = np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0) if centre_mm is None else np.asarray(centre_mm, float)
    poses[:, :3, 3] -= np.einsum("vij,j->vi", poses[:, :3, :3], centre)  # look at the centre, keep model frame
    V = len(poses)
    dist = float(np.linalg.norm(poses[0][:3, 3]))
    # fixed clip planes for all views: the model fits in a sphere of radius <= diameter
    saved = (renderer.znear, renderer.zfar)
    renderer.znear, renderer.zfar = max(dist - 1.5 * diameter_mm, 1e-3 * dist), dist + 1.5 * diameter_mm
    rgb = np.zeros((V, height, width, 3), np.uint8)
    depth = np.zeros((V, height, width), np.float32)
    t0 = time.perf_counter()
    try:
        for v, pose in enumerate(poses):
            res = renderer.render([(mesh, pose)], with_instances=False)
            rgb[v], depth[v] = res.rgb, res.depth_mm
    finally:
        renderer.znear, renderer.zfar = saved
        if own:
            renderer.close()
    if timing is not None:
        timing.append(TemplateTiming(V, time.perf_counter() - t0))
    mask = depth > 0
    rgb[~mask] = 0
    return Templates(rgb=rgb, depth_mm=depth, mask=mask, R=poses[:, :3, :3].copy(), t_mm=poses[:, :3, 3].copy(),
                     K=K.copy())
