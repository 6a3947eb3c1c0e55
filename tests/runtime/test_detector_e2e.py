"""End to end on a rendered scene (pybullet TinyRenderer: duck + cube on a checker plane, RGB-D + masks):
toy bundle (toy DINOv3 graph, templates rendered the same way) -> Detector with an oracle proposal
source -> BOP JSON, timings, overlay; plus the torch-free subprocess check."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from clon.artifacts.bop_results import read_results, validate_results
from clon.artifacts.object_set import Templates
from clon.runtime.detections import TIMING_KEYS
from clon.runtime.detector import ConfigError, Detector, DetectorConfig, select_prompts
from clon.runtime.inputs import InputError
from clon.runtime.proposals import Proposals
from clon.artifacts.manifest import PromptEntry
from clon.export.toy_bundle import toy_bundle
from clon.runtime.viz import write_overlay

W, H = 320, 240
NEAR, FAR = 0.01, 2.0
FOV = 60.0
F_GL2CV = np.diag([1.0, -1.0, -1.0])
OBJECTS = [("duck", 1, "duck_vhacd.urdf"), ("cube", 2, "cube_small.urdf")]


def _K():
    fy = (H / 2) / np.tan(np.radians(FOV) / 2)
    return np.array([[fy, 0, W / 2], [0, fy, H / 2], [0, 0, 1.0]])


def _render(p, cid, eye, target):
    view = p.computeViewMatrix(eye, target, [0, 0, 1])
    proj = p.computeProjectionMatrixFOV(FOV, W / H, NEAR, FAR)
    _, _, rgb, dep, seg = p.getCameraImage(W, H, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=cid)
    rgb = np.asarray(rgb, np.uint8).reshape(H, W, 4)[..., :3].copy()
    d = np.asarray(dep, np.float64).reshape(H, W)
    depth_mm = (FAR * NEAR / (FAR - (FAR - NEAR) * d) * 1000.0).astype(np.float32)
    seg = np.asarray(seg).reshape(H, W)
    V = np.asarray(view, np.float64).reshape(4, 4).T  # column-major world -> GL camera
    return rgb, depth_mm, seg, V


def _pose_cv(p, cid, body, V):
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
    R_wo = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    R = F_GL2CV @ V[:3, :3] @ R_wo
    t = F_GL2CV @ (V[:3, :3] @ np.asarray(pos) + V[:3, 3])
    return R, t * 1000.0


def _model_points(p, cid, body):
    n, verts = p.getMeshData(body, physicsClientId=cid)
    if n > 0:
        pts = np.asarray(verts, np.float64)
    else:  # box primitive (cube_small: 5 cm): sample its surface
        g = np.linspace(-0.025, 0.025, 9)
        pts = np.array([[x, y, z] for x in g for y in g for z in g if max(abs(x), abs(y), abs(z)) == 0.025])
    rng = np.random.default_rng(0)
    return (pts[rng.choice(len(pts), 256)] * 1000.0).astype(np.float32)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    p = pytest.importorskip("pybullet", reason="the rendered test scene needs pybullet (offline extra)")
    import pybullet_data

    tmp = tmp_path_factory.mktemp("runtime_e2e")
    templates, points = [], []
    for name, _, urdf in OBJECTS:  # templates: each object alone, 8 views around it
        cid = p.connect(p.DIRECT)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        body = p.loadURDF(urdf, [0, 0, 0], physicsClientId=cid)
        lo, hi = (np.asarray(v) for v in p.getAABB(body, physicsClientId=cid))
        centre = (lo + hi) / 2
        views = []
        for k in range(8):
            az, el = 2 * np.pi * k / 8, np.radians(25 + 30 * (k % 2))
            eye = centre + 0.3 * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
            rgb, depth, seg, V = _render(p, cid, eye.tolist(), centre.tolist())
            R, t = _pose_cv(p, cid, body, V)
            views.append((rgb * (seg == body)[..., None], np.where(seg == body, depth, 0), seg == body, R, t))
        templates.append(Templates(
            rgb=np.stack([v[0] for v in views]).astype(np.uint8), depth_mm=np.stack([v[1] for v in views]),
            mask=np.stack([v[2] for v in views]), R=np.stack([v[3] for v in views]), t_mm=np.stack([v[4] for v in views]), K=_K()))
        points.append(_model_points(p, cid, body))
        p.disconnect(physicsClientId=cid)
    bundle = toy_bundle(tmp / "toy.clon", templates, [o[0] for o in OBJECTS], [o[1] for o in OBJECTS], np.stack(points), work_dir=tmp)

    cid = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
    p.loadURDF("plane.urdf", physicsClientId=cid)
    duck = p.loadURDF(OBJECTS[0][2], [0.05, 0, 0.0], physicsClientId=cid)
    cube = p.loadURDF(OBJECTS[1][2], [-0.06, 0.02, 0.025], p.getQuaternionFromEuler([0, 0, 0.4]), physicsClientId=cid)
    rgb, depth, seg, V = _render(p, cid, [0, -0.25, 0.3], [0, 0, 0.02])
    p.disconnect(physicsClientId=cid)
    gt = {1: seg == duck, 2: seg == cube}
    assert all(m.sum() > 200 for m in gt.values())
    return {"bundle": bundle, "rgb": rgb, "depth": depth, "K": _K(), "gt": gt, "tmp": tmp}


def oracle(scene):
    """GT masks + a duplicate of the duck (NMS must merge it) + a patch of the floor (a distractor)."""
    gt = scene["gt"]
    floor = np.zeros((H, W), bool)
    floor[200:235, 10:80] = True
    masks = np.stack([gt[1], gt[2], gt[1].copy(), floor])
    masks[2, :, :] &= np.roll(gt[1], 1, axis=1) | gt[1]
    scores = np.array([0.9, 0.8, 0.7, 0.6], np.float32)

    def source(rgb):
        from clon.runtime.descriptors import mask_boxes

        return Proposals(masks.copy(), mask_boxes(masks), scores.copy(), np.array([0, 1, 0, 0], np.int32))

    return source


def test_end_to_end_rgbd_bop_json_timings_overlay(scene):
    det = Detector.from_bundle(scene["bundle"], DetectorConfig(tau_match=0.0), proposal_source=oracle(scene))
    dets = det(scene["rgb"], depth_mm=scene["depth"], K=scene["K"])
    assert dets.counts["proposals"] == 4 and dets.counts["proposals_nms"] == 3  # the duplicate is merged
    assert len(dets) == 3
    assert dets.random_weights is True
    # the two real objects get their own identity (toy features: yellow duck vs white cube)
    by_area = {int(m.sum()): oid for m, oid in zip(dets.masks, dets.object_ids)}
    assert by_area[int(scene["gt"][1].sum())] == 1 and by_area[int(scene["gt"][2].sum())] == 2
    # all three cues were available (RGB-D) and in [0, 1]
    for cue in (dets.s_sem, dets.s_app, dets.s_geo):
        assert np.all((cue >= 0) & (cue <= 1))
    for k in TIMING_KEYS:
        assert k in dets.timings
    for k in ("nms", "crops", "descriptor", "scoring", "total"):
        assert dets.timings[k] > 0
    records = dets.to_bop(scene_id=3, image_id=7)
    validate_results(records, require_segm=True)
    assert len({r["time"] for r in records}) == 1 and records[0]["time"] == pytest.approx(dets.timings["total"])
    out = scene["tmp"] / "viz" / "000003_000007.png"
    write_overlay(out, scene["rgb"], dets)
    import cv2

    img = cv2.imread(str(out))
    assert img is not None and img.shape == (H, W, 3)
    assert np.abs(img[..., ::-1].astype(int) - scene["rgb"]).sum() > 0


def test_rgb_only_drops_geometry_and_renormalises(scene):
    det = Detector.from_bundle(scene["bundle"], DetectorConfig(tau_match=0.0), proposal_source=oracle(scene))
    rgbd = det(scene["rgb"], depth_mm=scene["depth"], K=scene["K"])
    rgb_only = det(scene["rgb"])
    assert np.all(np.isnan(rgb_only.s_geo))
    # weights (0.6, 0.2, 0.2) -> (0.75, 0.25) over sem/app
    np.testing.assert_allclose(rgb_only.scores, 0.75 * rgb_only.s_sem + 0.25 * rgb_only.s_app, atol=1e-5)
    np.testing.assert_allclose(rgbd.scores, 0.6 * rgbd.s_sem + 0.2 * rgbd.s_app + 0.2 * rgbd.s_geo, atol=1e-5)
    sem = Detector.from_bundle(scene["bundle"], DetectorConfig(tau_match=0.0, weights="semantic"), proposal_source=oracle(scene))(scene["rgb"])
    np.testing.assert_allclose(sem.scores, sem.s_sem, atol=1e-6)
    strict = Detector.from_bundle(scene["bundle"], DetectorConfig(tau_match=0.99), proposal_source=oracle(scene))(scene["rgb"])
    assert len(strict) < len(rgb_only)
    with pytest.raises(ConfigError, match="no weight"):
        Detector.from_bundle(scene["bundle"], DetectorConfig(weights=(0, 0, 1)), proposal_source=oracle(scene))(scene["rgb"])


def test_bad_inputs_are_named_errors(scene):
    det = Detector.from_bundle(scene["bundle"], proposal_source=oracle(scene))
    rgb, depth, K = scene["rgb"], scene["depth"], scene["K"]
    with pytest.raises(InputError, match="without camera intrinsics"):
        det(rgb, depth_mm=depth)
    with pytest.raises(InputError, match="depth is"):
        det(rgb, depth_mm=depth[:100], K=K)
    with pytest.raises(InputError, match="metres"):
        det(rgb, depth_mm=depth / 1000.0, K=K)
    with pytest.raises(InputError, match="uint8"):
        det(rgb.astype(np.float32) / 255)
    with pytest.raises(InputError, match=r"\[H,W,3\]"):
        det(rgb[..., :2])
    with pytest.raises(InputError, match="NaN"):
        det(rgb, depth_mm=depth, K=np.full((3, 3), np.nan))
    with pytest.raises(ConfigError, match="prompt_set"):
        DetectorConfig(prompt_set="everything")
    # documented conversions: gray -> 3 channels; NaN depth = no measurement
    gray = det(rgb.mean(axis=2).astype(np.uint8))
    assert gray.image_hw == (H, W)
    holes = depth.copy()
    holes[:50] = np.nan
    assert len(det(rgb, depth_mm=holes, K=K)) >= 1


def test_prompt_set_selection():
    prompts = [
        PromptEntry("object", -1, -1, False),
        PromptEntry("small object", -1, -1, False),
        PromptEntry("rubber duck", 1, 0, False),
        PromptEntry("toy bird", 1, 1, False),
        PromptEntry("yellow object", 1, 2, True),
        PromptEntry("white object", 2, 0, True),
        PromptEntry("dice", 2, 1, False),
    ]
    assert select_prompts(prompts, "generic").tolist() == [0, 1]
    assert select_prompts(prompts, "generic+colour").tolist() == [0, 1, 4, 5]
    assert select_prompts(prompts, "generic+top1").tolist() == [0, 1, 2, 6]
    assert select_prompts(prompts, "generic+top1+colour").tolist() == [0, 1, 2, 4, 5, 6]
    assert select_prompts(prompts, "full").tolist() == list(range(7))


BLOCKER = """
import sys, importlib.abc
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'transformers', 'torchvision'):
            raise ImportError('blocked in the torch-free test: ' + name)
        return None
sys.meta_path.insert(0, _Block())
"""


def test_detection_is_torch_free(scene, tmp_path):
    """Detection in a subprocess where torch/transformers cannot be imported; neither ends up loaded."""
    gt = scene["gt"]
    np.savez(tmp_path / "scene.npz", rgb=scene["rgb"], depth=scene["depth"], K=scene["K"], masks=np.stack([gt[1], gt[2]]))
    code = BLOCKER + textwrap.dedent(f"""
        import numpy as np
        from clon.runtime.detector import Detector, DetectorConfig
        from clon.runtime.descriptors import mask_boxes
        from clon.runtime.proposals import Proposals
        from clon.artifacts.bop_results import write_results
        import clon.runtime.server, clon.runtime.client, clon.runtime.cli, clon.runtime.viz
        d = np.load({str(tmp_path / 'scene.npz')!r})
        masks = d['masks']
        src = lambda rgb: Proposals(masks, mask_boxes(masks), np.array([0.9, 0.8], np.float32), np.zeros(2, np.int32))
        det = Detector.from_bundle({str(scene['bundle'])!r}, DetectorConfig(tau_match=0.0), proposal_source=src)
        dets = det(d['rgb'], depth_mm=d['depth'], K=d['K'])
        write_results({str(tmp_path / 'out.json')!r}, dets.to_bop(0, 0))
        bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'transformers')]
        assert not bad, bad
        print('OK', len(dets))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "OK 2"
    assert len(read_results(tmp_path / "out.json")) == 2


def test_server_answers_and_keeps_serving(scene):
    import http.client
    import threading

    import cv2

    from clon.runtime.client import DetectionClient, DetectionServerError
    from clon.runtime.server import make_server

    det = Detector.from_bundle(scene["bundle"], DetectorConfig(tau_match=0.0), proposal_source=oracle(scene))
    server = make_server(det, "127.0.0.1", 0, max_body_bytes=8 * 1024 * 1024)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    host, port = server.server_address[:2]
    try:
        client = DetectionClient(f"http://{host}:{port}", timeout=60)
        health = client.health()
        assert health["status"] == "ok" and [o["name"] for o in health["objects"]] == ["duck", "cube"]
        recs = client.detect(scene["rgb"], depth_mm=scene["depth"], K=scene["K"])
        local = det(scene["rgb"], depth_mm=scene["depth"], K=scene["K"]).to_records()
        assert [r["category_id"] for r in recs] == [r["category_id"] for r in local]
        np.testing.assert_allclose([r["score"] for r in recs], [r["score"] for r in local], atol=1e-6)
        full = client.detect_full(scene["rgb"], with_masks=True)
        assert "segmentation" in full["detections"][0] and full["timings"]["total"] > 0 and full["random_weights"]

        def raw(method, path, body=b"", headers=None):
            conn = http.client.HTTPConnection(host, port, timeout=30)
            conn.request(method, path, body=body, headers=headers or {})
            r = conn.getresponse()
            out = (r.status, json.loads(r.read() or b"{}"))
            conn.close()
            return out

        ok, png = cv2.imencode(".png", scene["rgb"][..., ::-1])
        status, body = raw("POST", "/detect", png.tobytes(), {"Content-Type": "image/png"})
        assert status == 200 and len(body["detections"]) == len(local)
        assert raw("POST", "/detect", b"garbage", {"Content-Type": "image/png"})[0] == 400
        assert raw("POST", "/detect", b"garbage", {"Content-Type": "application/x-npz"})[0] == 400
        assert raw("POST", "/detect", b"x", {"Content-Type": "text/plain"})[0] == 415
        assert raw("GET", "/nothing")[0] == 404
        assert raw("GET", "/detect")[0] == 405
        status, body = raw("POST", "/detect", b"", {"Content-Type": "image/png", "Content-Length": str(10**9)})
        assert status == 413 and "exceeds" in body["error"]
        with pytest.raises(DetectionServerError, match="400.*intrinsics"):
            client.detect(scene["rgb"], depth_mm=scene["depth"])
        with pytest.raises(DetectionServerError, match="400.*uint8"):
            client.detect(scene["rgb"].astype(np.float32))
        assert len(client.detect(scene["rgb"])) == len(local)  # still serving after all that
    finally:
        server.shutdown()
        server.server_close()
    with pytest.raises(DetectionServerError, match="cannot reach"):
        DetectionClient(f"http://{host}:{port}", timeout=5).health()


@pytest.mark.parametrize("mode", ["zero", "drop"])
def test_proposal_without_valid_patch_keeps_or_drops_appearance(scene, mode):
    """A mask too thin to half-cover any 16 x 16 crop patch has no appearance evidence: SAM-6D keeps
    w_app with S_app = 0 ("zero", default); "drop" renormalises over semantic (+ geometry)."""
    sliver = np.zeros((H, W), bool)
    sliver[100, 40:200] = True  # one row: after the crop resize no patch is > 50 % mask

    def source(rgb):
        from clon.runtime.descriptors import mask_boxes

        return Proposals(sliver[None].copy(), mask_boxes(sliver[None]), np.array([0.9], np.float32), np.zeros(1, np.int32))

    det = Detector.from_bundle(scene["bundle"], DetectorConfig(tau_match=-1.0, min_mask_area=1, app_no_patch=mode),
                               proposal_source=source)
    dets = det(scene["rgb"])  # RGB only: w_geo is dropped in both modes
    assert len(dets) == 1
    w_sem, w_app, _ = det.weights
    if mode == "zero":
        assert dets.s_app[0] == 0.0
        assert dets.scores[0] == pytest.approx(dets.s_sem[0] * w_sem / (w_sem + w_app), rel=1e-5)
    else:
        assert np.isnan(dets.s_app[0])
        assert dets.scores[0] == pytest.approx(dets.s_sem[0], rel=1e-5)


def test_unknown_app_no_patch_mode_is_refused():
    with pytest.raises(ConfigError, match="app_no_patch"):
        DetectorConfig(app_no_patch="ignore")


def test_package_exports_are_torch_free():
    code = BLOCKER + "from clon.runtime import Detector, DetectorConfig, read_image\nprint(Detector.__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "Detector"


def test_banner_wraps_inside_a_narrow_image():
    """The random-weights banner used to run past the right edge of small images ('...meaninglessess')."""
    import cv2

    from clon.runtime.viz import banner_lines, draw_banner

    text = "RANDOM WEIGHTS - detections are meaningless"
    lines = banner_lines(text, 150)
    assert " ".join(lines) == text and len(lines) > 1
    assert all(cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] <= 150 for line in lines)
    img = draw_banner(np.full((120, 162, 3), 128, np.uint8), text)
    assert (img[:, -1] == 0).any() and (img[-1] == 128).all()  # the band spans the width, the picture below stays
