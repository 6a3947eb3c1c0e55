"""One simulated pick-and-place that closes the loop: MuJoCo frame -> detection -> table -> IK -> bus -> physics.

The overhead camera of ``MujocoTableScene`` renders the object on the ArUco board; the table homography is
calibrated from that frame (``calibrate_table``), the object is detected (the CLON runtime with a bundle, else
``RenderedMaskOracle``: MuJoCo's own segmentation, plainly labelled as ground truth), its box centre becomes a
table point, ``pick_grasp`` plans the grasp from the detection's 6D pose (the oracle's: the simulator's true
pose, or ``oracle_pose``'s estimate) or takes the jaw yaw, width and height from the mask and the rendered depth,
``plan_pick`` solves the IK, and ``execute`` streams the goals through ``FeetechBus`` to a ``PhysicsSimBus``
whose motors are the MuJoCo joints. The object's own trajectory gives the result: how high it was lifted
and how far from the place point it came to rest.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from clon.display import printable
from clon.errors import ClonError
from clon.robot.feetech.errors import BusError, MotorOverloadError
from clon.robot.grasp import DepthError, GraspMaskError
from clon.robot.kinematics import UnreachableError
from clon.robot.motor_calibration import Calibration
from clon.robot.pose_grasp import PoseGraspError, record_pose
from clon.robot.pick import (
    DetectionSource,
    MotionError,
    NoDetectionError,
    PickConfig,
    apply_grasp,
    pick_grasp,
    execute,
    format_trajectory,
    goals_for,
    interpolate,
    joints_from_bus,
    locate_target,
    plan_pick,
)
from clon.robot.sim.mujoco_scene import REST_POSE_DEG, MujocoTableScene, SimObject
from clon.robot.sim.object_mesh import DEFAULT_DENSITY
from clon.robot.sim.physics import PhysicsSimBus
from clon.robot.table_calibration import TableCalibration, calibrate_table

MIN_LIFT_M = 0.03  # success: the object rose at least this much ...
MAX_PLACE_ERROR_M = 0.02  # ... and came to rest this close to the place point (table plane)
SETTLE_S = 0.5  # simulated seconds for the object to settle before the frame and after the pick
# Simulated time per bus packet (lockstep): the pick polls Present_Load + Present_Position (two sync reads,
# ~1 ms each at 1 Mbaud) then sleeps 3 ms, so about 4 ms of the arm's time pass per packet on a real bus.
PACKET_DT_S = 0.004
TRUE_POSE_SOURCE = "ground truth (MuJoCo)"  # the oracle's pose: the simulator's, not an estimate
ORACLE_LABEL = ("GROUND-TRUTH MASK from MuJoCo's segmentation render (an oracle, NOT the CLON detector); "
                "pass --bundle BUNDLE for the CLON runtime")


class RenderedMaskOracle:
    """Not a detector: the object's ground-truth mask from the renderer, as a runtime-style record."""

    label = ORACLE_LABEL

    def __init__(self, name: str) -> None:
        self.name = name
        self.mask: np.ndarray | None = None  # set from ``MujocoTableScene.render`` before each call
        self.pose: dict | None = None  # the simulator's true pose ({R 9, t mm, source}), when one is wanted

    def __call__(self, rgb: np.ndarray, depth_mm=None, K=None) -> list[dict]:
        if self.mask is None or not self.mask.any():
            return []
        rows, cols = np.nonzero(self.mask)
        x, y = float(cols.min()), float(rows.min())
        bbox = [x, y, float(cols.max()) + 1.0 - x, float(rows.max()) + 1.0 - y]
        rec = {"category_id": 1, "name": self.name, "bbox": bbox, "score": 1.0, "mask": self.mask.copy()}
        return [rec | ({"pose": dict(self.pose)} if self.pose else {})]


@dataclass
class SimPickResult:
    object: str
    truth_xy: tuple[float, float]  # table m, where the object stood
    place_xy: tuple[float, float]
    detector: str
    detected_xy: tuple[float, float] | None = None
    lift_m: float = 0.0  # highest rise of the object above where it rested
    final_xy: tuple[float, float] | None = None  # table m, where it came to rest
    place_error_m: float | None = None
    success: bool = False
    cause: str = ""  # "" on success, else a short failure class (see ``FAILURE_CAUSES``)
    detail: str = ""
    notes: list[str] = field(default_factory=list)
    grasp_source: str = ""  # "pose" or "mask": what the grasp was planned from
    dry_run: bool = False  # planned only: nothing moved, nothing judged

    def to_json(self) -> dict:
        return asdict(self)


FAILURE_CAUSES = ("no detection", "IK out of reach", "grasp not feasible", "overload", "motion timeout",
                  "bus fault", "not lifted (missed or slipped)", "dropped in transit", "placed too far")


def _classify(exc: BaseException) -> str:
    for kind, cause in ((NoDetectionError, "no detection"), (UnreachableError, "IK out of reach"),
                        ((GraspMaskError, DepthError, PoseGraspError), "grasp not feasible"), (MotorOverloadError, "overload"),
                        (MotionError, "motion timeout"), (BusError, "bus fault")):
        if isinstance(exc, kind):
            return cause
    raise exc  # anything else is a bug, not a pick outcome


def run_sim_pick(object_name: str, target_xy, place_xy, cal: Calibration, cfg: PickConfig,
                 yaw_table_deg: float = 0.0, detect: DetectionSource | None = None, detector_label: str | None = None,
                 min_score: float = 0.0, log: Callable[[str], None] = lambda s: None,
                 on_step: Callable[[int, str], None] | None = None, frame_out: dict | None = None,
                 grasp_yaw_deg: float | None = None, roll_deg: float | None = None, grasp_height: float | None = None,
                 link_loss: float = 0.0, dry_run: bool = False, objects: Mapping[str, SimObject] | None = None,
                 density: float = DEFAULT_DENSITY, record: "PickRecorder | None" = None, grasp: str = "auto",
                 place_yaw_deg: float | None = None, model_points: Callable[[str], np.ndarray | None] | None = None,
                 oracle_pose: Callable | None = None) -> SimPickResult:
    """Stand ``object_name`` at ``target_xy`` (table m) turned by ``yaw_table_deg``, and pick it to ``place_xy``.
    ``grasp_yaw_deg`` / ``roll_deg`` / ``grasp_height`` override the mask's and the depth's choice (the pick's
    --grasp-yaw / --yaw / --grasp-height); ``link_loss`` drops status packets; ``dry_run`` only plans.
    ``objects``: meshes beyond the built-in ones (``objects_from_set``), of ``density`` kg/m^3; ``record``
    gets the overhead camera's view after the settle and every few goals. ``grasp``: pose / mask / auto
    (``GRASP_SOURCES``); the oracle's record carries the simulator's true pose unless ``grasp`` is mask, a
    detector's pose is read against ``model_points(name)`` (mm, the bundle's model frame); ``place_yaw_deg``:
    the placed object's table yaw (pose grasp only); ``oracle_pose``: ``(mask, depth m, K) -> pose record``
    for the oracle instead of the true pose (``oracle_pose.EstimatedOraclePose``, with ``model_points``)."""
    scene = MujocoTableScene(object_name, objects=objects, density=density)
    oracle = None
    if detect is None:
        oracle = RenderedMaskOracle(object_name)
        detect, detector_label = oracle, oracle.label
    res = SimPickResult(object_name, (float(target_xy[0]), float(target_xy[1])),
                        (float(place_xy[0]), float(place_xy[1])), detector_label or "?")
    sim = PhysicsSimBus(cal, packet_dt=PACKET_DT_S, model=scene.model, object_joint=scene.joint, start_deg=REST_POSE_DEG)
    bus = track = None
    try:
        z0, rgb, depth, mask = _settled_frame(scene, sim, target_xy, yaw_table_deg)
        if record is not None:
            record.start(scene, rgb)
        if frame_out is not None:
            frame_out.update(rgb=rgb, depth=depth, mask=mask)
        if oracle is not None:
            oracle.mask = mask
            if grasp != "mask":
                oracle.pose = _oracle_pose(scene, sim, oracle_pose, mask, depth)
        table = _table_from_frame(scene, rgb, log)
        try:
            xy, rec = _locate(res, rgb, detect, table, min_score, log, depth * 1000.0, scene.intrinsics())
            points = _model_points(rec, scene, model_points)
            xy = _choose_grasp(res, cfg, rec, xy, rgb, depth, table, scene, cal, (grasp, points, place_yaw_deg),
                               grasp_yaw_deg, roll_deg, grasp_height, log)
            plan = plan_pick(xy, place_xy, scene.base, cal, cfg)
            bus = _connect(sim, cal, link_loss)
            start_q, start_g = joints_from_bus(bus, cal)
            steps = interpolate(plan.waypoints, cfg, start_q, start_g)
            goals = goals_for(steps, cal)
            if dry_run:
                log(format_trajectory(plan, steps, goals))
                log("dry run: nothing was moved")
                res.dry_run = True
                return res
            track = _Tracker(sim, z0)
            _execute(sim, bus, cal, cfg, steps, goals, track, _recording(on_step, record, sim), log)
        except ClonError as exc:
            res.cause, res.detail = _classify(exc), str(exc)
        if track is not None:
            res.lift_m = track.lift()
        sim.step_for(SETTLE_S)
        if record is not None:
            record.frame(sim, hold=record.fps // 2)
        _judge(res, scene, sim, track)
        return res
    finally:
        if bus is not None:
            bus.disconnect()
        sim.stop()
        if record is not None:
            record.close()
        scene.close()


class PickRecorder:
    """The overhead camera's view of a pick as an MP4 (OpenCV ``VideoWriter``, fourcc ``mp4v``): the settled
    frame, then one frame every ``every`` goals, then the final rest."""

    def __init__(self, path: str | Path, every: int = 2, fps: int = 15) -> None:
        if Path(path).suffix.lower() != ".mp4":
            raise ClonError(f"--record {printable(str(path))}: expected a .mp4 file name")
        if not Path(path).resolve().parent.is_dir():
            raise ClonError(f"--record {printable(str(path))}: folder {printable(str(Path(path).resolve().parent))} "
                            "does not exist")
        if not 1 <= every <= 1000:
            raise ClonError(f"--record-every {every}: expected 1..1000 goals")
        self.path, self.every, self.fps = Path(path), every, fps
        self.frames = 0
        self._writer = self._scene = None

    def start(self, scene: MujocoTableScene, rgb: np.ndarray) -> None:
        import cv2

        h, w = rgb.shape[:2]
        self._scene = scene
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(self.fps), (w, h))
        if not self._writer.isOpened():
            raise ClonError(f"--record {printable(str(self.path))}: OpenCV could not open an mp4v writer there")
        self._write(rgb, self.fps // 2)

    def frame(self, sim, hold: int = 1) -> None:
        if self._writer is not None:
            self._write(self._scene.render_rgb(sim.data), hold)

    def _write(self, rgb: np.ndarray, n: int) -> None:
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        for _ in range(max(1, n)):
            self._writer.write(bgr)
            self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


def _recording(on_step, record: PickRecorder | None, sim):
    """``on_step`` that also hands every ``record.every``-th goal's view to the recorder."""
    if record is None:
        return on_step

    def step(i: int, phase: str) -> None:
        if i % record.every == 0:
            record.frame(sim)
        if on_step is not None:
            on_step(i, phase)

    return step


def _settled_frame(scene: MujocoTableScene, sim: PhysicsSimBus, target_xy, yaw_table_deg: float):
    """The object placed and settled on the table: its resting height and the overhead RGB, depth and mask."""
    xyz, quat = scene.object_pose_for(target_xy, yaw_table_deg)
    sim.place_block(xyz, quat)
    sim.step_for(SETTLE_S)
    z0 = float(sim.block_position()[2])
    rgb, depth, mask = scene.render(sim.data)
    return z0, rgb, depth, mask


def _table_from_frame(scene: MujocoTableScene, rgb: np.ndarray, log: Callable[[str], None]) -> TableCalibration:
    """The table homography from the ArUco board in the rendered frame, as on the real arm."""
    table = calibrate_table(np.ascontiguousarray(rgb[..., ::-1]), scene.layout)
    log(f"table calibration from the rendered ArUco board: markers {table.marker_ids}, "
        f"rms {table.rms_error_m * 1000:.2f} mm")
    return table


def _locate(res: SimPickResult, rgb: np.ndarray, detect: DetectionSource, table: TableCalibration, min_score: float,
            log: Callable[[str], None], depth_mm: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, dict]:
    """Detection (given the rendered depth, mm, and K: a runtime detector adds poses): the object's table point
    (into ``res``) and its record, with the error against the truth."""
    xy, rec = locate_target(rgb, detect, res.object, table, min_score, depth_mm, k)
    res.detected_xy = (float(xy[0]), float(xy[1]))
    log(f"{res.object}: score {float(rec['score']):.3f} -> table ({xy[0]:.4f}, {xy[1]:.4f}) m; truth "
        f"{res.truth_xy}: table-point error {np.hypot(*(np.asarray(xy) - res.truth_xy)) * 1000:.1f} mm")
    return xy, rec


def _oracle_pose(scene: MujocoTableScene, sim, estimator, mask: np.ndarray, depth: np.ndarray) -> dict | None:
    """The oracle record's pose: the simulator's true one, or ``estimator``'s from the mask and depth."""
    if estimator is not None:
        return estimator(mask, depth, scene.intrinsics())
    R, t = scene.true_pose_cam(sim.data)
    return {"R": R.reshape(9).tolist(), "t": t.tolist(), "score": 1.0, "source": TRUE_POSE_SOURCE}


def _model_points(rec: dict, scene: MujocoTableScene, model_points) -> np.ndarray | None:
    """The model points (mm) a record's pose refers to: the scene's own mesh for the simulator's true pose,
    else ``model_points(name)`` (the detector's model frame), else None."""
    pose = rec.get("pose") or {}
    if pose.get("source") == TRUE_POSE_SOURCE:
        return scene.model_points_mm()
    return None if model_points is None or not pose else model_points(str(rec.get("name")))


def _choose_grasp(res: SimPickResult, cfg: PickConfig, rec: dict, xy, rgb: np.ndarray, depth: np.ndarray,
                  table: TableCalibration, scene: MujocoTableScene, cal: Calibration, source: tuple,
                  grasp_yaw_deg: float | None, roll_deg: float | None, grasp_height: float | None,
                  log: Callable[[str], None]):
    """Jaw yaw, grasp height, width and opening from the pose or the mask and depth (``source``: mode,
    model points, place yaw) into ``cfg``; returns the table point to grasp."""
    mode, points, place_yaw = source
    grasp = pick_grasp(mode, rec, points, xy, rgb.shape[:2], table, scene.base, cal, depth, scene.intrinsics(),
                       place_yaw, yaw_table_deg=grasp_yaw_deg, roll_deg=roll_deg, height_m=grasp_height,
                       default_height=cfg.grasp_height)
    res.notes += grasp.notes
    res.grasp_source = "pose" if record_pose(rec) is not None and mode != "mask" else "mask"
    for note in grasp.notes:
        log(f"  {note}")
    apply_grasp(cfg, grasp)
    return np.asarray(grasp.centre_table if grasp.centre_table is not None else xy, float)


# A status packet's timeout on the simulated bus (ms). The servos answer from a thread of this process, which a
# loaded host can leave unscheduled for longer than a real bus's timeout: on a lossless link a missing answer
# is such a stall, not a fault, and is waited for; on a lossy one (``link_loss``) a dropped packet is the fault
# under test and the real bus's timeout applies.
SIM_STATUS_TIMEOUT_MS = {"lossless": 5000, "lossy": 200}


def _connect(sim: PhysicsSimBus, cal: Calibration, link_loss: float):
    """The simulator serving, its link as lossy as asked, and a ``FeetechBus`` on it with ``cal`` written."""
    sim.start()
    if link_loss:
        sim.set_link(loss=link_loss, seed=0)
    return sim.calibrated_bus(cal, min_timeout_ms=SIM_STATUS_TIMEOUT_MS["lossy" if link_loss else "lossless"])


def _execute(sim: PhysicsSimBus, bus, cal: Calibration, cfg: PickConfig, steps, goals, track: "_Tracker",
             on_step: Callable[[int, str], None] | None, log: Callable[[str], None]) -> None:
    """Stream the goals through ``FeetechBus``, tracking the object's height after every goal."""

    def step_done(i: int, phase: str) -> None:
        track(phase)
        if on_step is not None:
            on_step(i, phase)

    log(f"executing {len(goals)} goals through FeetechBus on the simulated bus {sim.port}")
    execute(bus, cal, goals, cfg, [s.label for s in steps], step_done, clock=sim.clock)


class _Tracker:
    """The object's height while the arm carries it (close .. open), and whether it was still held at 'lower'."""

    def __init__(self, sim, z0: float) -> None:
        self.sim, self.z0, self.max_z, self.held_at_lower = sim, z0, z0, None

    def __call__(self, phase: str) -> None:
        z = float(self.sim.block_position()[2])
        if phase in ("close", "lift", "above place", "lower"):
            self.max_z = max(self.max_z, z)
        if phase == "above place":
            self.held_at_lower = z - self.z0 > MIN_LIFT_M

    def lift(self) -> float:
        return self.max_z - self.z0


def _judge(res: SimPickResult, scene, sim, track) -> None:
    p = sim.block_position()
    inv = np.linalg.inv(scene.base.matrix())
    final = (inv @ np.r_[p, 1.0])[:2]
    res.final_xy = (float(final[0]), float(final[1]))
    res.place_error_m = float(np.hypot(*(final - np.asarray(res.place_xy))))
    res.success = not res.cause and res.lift_m >= MIN_LIFT_M and res.place_error_m <= MAX_PLACE_ERROR_M
    if res.success or res.cause:
        return
    if res.lift_m < MIN_LIFT_M:
        res.cause = "not lifted (missed or slipped)"
    elif track is not None and track.held_at_lower is False:
        res.cause = "dropped in transit"
    else:
        res.cause = "placed too far"
    res.detail = f"lift {res.lift_m * 100:.1f} cm, place error {res.place_error_m * 100:.1f} cm"


def summary_line(res: SimPickResult) -> str:
    if res.dry_run:
        return f"simulated pick of the {res.object}: dry run (planned to {res.place_xy}, not executed)"
    verdict = "SUCCESS" if res.success else f"FAILED ({res.cause})"
    err = "n/a" if res.place_error_m is None else f"{res.place_error_m:.4f} m"
    return (f"simulated pick of the {res.object}: lift height {res.lift_m:.4f} m, placement error {err} from "
            f"{res.place_xy} -> {verdict} (success = lift >= {MIN_LIFT_M} m and within {MAX_PLACE_ERROR_M} m)")


def fast_config(**kw) -> PickConfig:
    """The pick's defaults with quicker motion caps, for tests and the benchmark (same checks, fewer goals)."""
    base = dict(velocity=3000, acceleration=100, max_step_deg=8.0, max_gripper_step=40.0)
    base.update(kw)
    return PickConfig(**base)


__all__ = ["RenderedMaskOracle", "PickRecorder", "SimPickResult", "FAILURE_CAUSES", "run_sim_pick", "summary_line", "fast_config",
           "MIN_LIFT_M", "MAX_PLACE_ERROR_M"]
