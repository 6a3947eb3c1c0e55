"""Fuzz: corrupt, truncated, dropped or garbage status packets from the simulated bus.

Whatever arrives, the driver answers with a named ClonError (BusError and its kin) or succeeds, and no
Goal_Position outside the calibration ever reaches a motor. Bounded: a fixed number of examples.
"""

import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is a dev dependency")
from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from clon.errors import ClonError  # noqa: E402
from clon.robot.feetech.bus import FeetechBus  # noqa: E402
from clon.robot.motor_calibration import default_calibration  # noqa: E402
from clon.robot.pick import PickConfig, execute  # noqa: E402
from clon.robot.sim.bus import SimBus, status_packet  # noqa: E402
from clon.robot.so101 import SO101_MOTORS  # noqa: E402

CAL = default_calibration()
CFG = PickConfig(velocity=3400, max_step_deg=8.0, max_gripper_step=50.0)
NAMES = [m.name for m in SO101_MOTORS]
RANGES = {m.id: (CAL.motors[m.name].range_min, CAL.motors[m.name].range_max) for m in SO101_MOTORS}
# a short motion: shoulder_pan and the gripper move a little from where the simulated arm starts (2048)
GOALS = [{**{n: 2048 for n in NAMES}, "shoulder_pan": 2048 + 40 * k, "gripper": 2048 + 30 * k} for k in (1, 2, 3)]

_byte = st.integers(0, 255)
_mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 63), st.integers(1, 255)),  # xor one byte
    st.tuples(st.just("truncate"), st.integers(0, 40)),
    st.tuples(st.just("drop")),
    st.tuples(st.just("garbage"), st.binary(min_size=1, max_size=40)),
    st.tuples(st.just("append"), st.binary(min_size=1, max_size=12)),
    # well-formed (checksum-valid) packets with any id, error byte and payload: the parser cannot reject these
    # (id None: the id of the reply it replaces, so the SDK takes it for the answer it waits for)
    st.tuples(st.just("forged"), st.one_of(st.none(), st.integers(0, 0xFD)), st.one_of(st.just(0), _byte),
              st.binary(max_size=6)),
)
# which replies (by index, in order) get which mutation; most replies pass untouched
_plan = st.dictionaries(st.integers(0, 60), _mutation, min_size=1, max_size=6)


def _mutate(reply: bytes, m: tuple) -> bytes:
    kind = m[0]
    if kind == "flip":
        if not reply:
            return reply
        b = bytearray(reply)
        b[m[1] % len(b)] ^= m[2]
        return bytes(b)
    if kind == "truncate":
        return reply[: m[1]]
    if kind == "drop":
        return b""
    if kind == "garbage":
        return m[1]
    if kind == "append":
        return reply + m[1]
    ident = m[1] if m[1] is not None else (reply[2] if len(reply) > 2 else 1)
    return status_packet(ident, m[2] & 0x7F, m[3])  # forged


class _Corruptor:
    def __init__(self, plan: dict) -> None:
        self.plan, self.n = plan, 0

    def __call__(self, reply: bytes) -> bytes:
        m = self.plan.get(self.n)
        self.n += 1
        return reply if m is None else _mutate(reply, m)


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(plan=_plan)
# known traps: a checksum-valid model-number reply without params (the SDK's ping indexes past it), a
# sync-read reply cut inside a packet, garbage instead of a torque read-back
@example(plan={1: ("forged", None, 0, b"")})
@example(plan={13: ("truncate", 9)})
@example(plan={14: ("forged", None, 0, b"\x01")})
@example(plan={15: ("garbage", b"\xff\xff\x01\x02\x00\xfc\xff")})
def test_corrupt_replies_give_named_errors_and_never_an_out_of_calibration_goal(plan):
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        sim.reply_filter = _Corruptor(plan)
        bus = FeetechBus(sim.port, min_timeout_ms=15, retries=0, calibration=CAL)
        try:
            bus.connect()
            bus.read("Present_Position", "elbow_flex")
            execute(bus, CAL, GOALS, CFG, step_timeout_s=0.3)
        except ClonError:
            pass  # named: BusError, CalibrationRangeError, StepCapError, MotionError ...
        finally:
            bus.disconnect()
        for mid, goal in sim.goal_log:
            lo, hi = RANGES[mid]
            assert lo <= goal <= hi, (mid, goal)


# ---- calibration files: whatever the numbers (seam-crossing ranges, duplicate keys), a file either loads into
# a calibration every motor's EPROM can store, or is a named CalibrationError; never a ValueError mid-write ----
from clon.robot.motor_calibration import CalibrationError, eprom_plan, load_calibration  # noqa: E402

_tick = st.one_of(st.integers(0, 4095), st.integers(-5000, 9000))
_motor_entry = st.fixed_dictionaries({
    "drive_mode": st.sampled_from([0, 1]),
    "homing_offset": st.one_of(st.integers(-2047, 2047), st.integers(-5000, 5000)),
    "range_min": _tick,
    "range_max": _tick,
})


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(entries=st.lists(_motor_entry, min_size=6, max_size=6), dup=st.one_of(st.none(), st.integers(0, 5)))
@example(entries=[{"drive_mode": 0, "homing_offset": 0, "range_min": 3149, "range_max": 945}] * 6, dup=None)
def test_any_calibration_file_loads_storable_or_is_a_named_error(tmp_path_factory, entries, dup):
    import json

    body = [f'"{m.name}": ' + json.dumps({"id": m.id, **e}) for m, e in zip(SO101_MOTORS, entries)]
    if dup is not None:
        body.append(body[dup])  # one motor given twice
    path = tmp_path_factory.mktemp("cal") / "cal.json"
    path.write_text("{" + ", ".join(body) + "}")
    try:
        cal = load_calibration(path)
    except CalibrationError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
        if dup is not None:
            assert f"duplicate key {SO101_MOTORS[dup].name!r}" in str(exc)
        return
    assert dup is None
    eprom_plan(cal, {m.name: m for m in SO101_MOTORS})  # every value fits its register: raises otherwise


# ---- cold start: any mix of latched faults is shown by `status`, and `recover` clears the releasable ones or
# names the rest; neither dies on the fault ----
_fault_mix = st.dictionaries(st.sampled_from([m.id for m in SO101_MOTORS]), st.sampled_from(["tripped", "overload"]),
                             min_size=1, max_size=3)


@settings(max_examples=12, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(faults=_fault_mix)
@example(faults={3: "tripped"})
@example(faults={6: "overload", 2: "tripped"})
def test_status_shows_and_recover_handles_any_latched_fault_mix(tmp_path, capsys, faults):
    import json

    from clon.cli import main

    path = CAL.save(tmp_path / "cal.json")
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        sim.calibrated_bus(CAL, min_timeout_ms=100).disconnect()
        for mid, kind in faults.items():
            sim.inject(mid, kind)
        capsys.readouterr()
        assert main(["robot", "status", "--port", sim.port, "--json"]) == 1
        shown = json.loads(capsys.readouterr().out)["motors"]
        assert {t["id"] for t in shown.values() if t["errors"] == ["overload"]} == set(faults)
        rc = main(["robot", "recover", "--port", sim.port, "--calibration", str(path), "--wait", "0"])
        err = capsys.readouterr().err
        stuck = sorted(mid for mid, kind in faults.items() if kind == "overload")
        if stuck:
            assert rc == 2 and err.count("\n") == 1 and "Power-cycle" in err
            assert all(f"(id {mid}): overload" in err for mid in stuck)
        else:
            assert rc == 0 and err == ""
        assert [m.id for m in SO101_MOTORS if sim.register(m.id, "Status")] == stuck
