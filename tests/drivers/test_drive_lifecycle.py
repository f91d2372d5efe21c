"""The drives' lifecycle (drivers.drive_lifecycle) against emulated CiA 402 drives on python-can's
virtual bus, through its seams only (a pacer and a record written here, no loop): the enable
sequence, the per-tick checks, quick stop until confirmed, NMT stop for a drive that never confirms,
and a safe stop that never raises."""

from __future__ import annotations

import copy
import itertools
import threading
import time

import numpy as np
import pytest

from amber_hil.config import can_config, read_robot_document, validate_robot_file
from amber_hil.drivers import cia402
from amber_hil.drivers.actuator_bus import ActuatorBus
from amber_hil.drivers.bus import open_buses
from amber_hil.drivers.cia402 import NmtCommand, State
from amber_hil.drivers.drive_lifecycle import (
    SAFE_STOP_CYCLES,
    SAFE_STOP_S,
    SAFE_STOP_WALL_S,
    DriveLifecycle,
    Expect,
    LifecycleLimits,
)

RAW = read_robot_document().doc
JOINTS = tuple(RAW["robot"]["joints"])
LIMITS = LifecycleLimits(stale_budget_cycles=5, enable_timeout_s=1.0, lockstep_timeout_s=0.005)
_ns = itertools.count()


class Pacer:
    """A lockstep `CyclePacer`: no deadlines, time advances one period per cycle."""

    period_s = 0.001
    realtime = False

    def __init__(self) -> None:
        self.index = 0

    @property
    def time_s(self) -> float:
        return self.index * self.period_s

    def feedback_deadline(self) -> float:
        return time.monotonic() + 0.05

    def wait_next(self) -> bool:
        self.index += 1
        return False


class Record:
    """A `LifecycleRecord` that keeps everything."""

    def __init__(self) -> None:
        self.notes: dict[str, object] = {}
        self.faults: list[tuple[float, str, str]] = []

    def note(self, key: str, value: object) -> None:
        self.notes[key] = value

    def add_fault(self, time: float, source: str, reason: str) -> None:
        self.faults.append((time, source, reason))


@pytest.fixture
def rig():
    """(lifecycle, emulated drives, record, pacer) with the drives served in their own thread."""
    from device_responder import Responder

    raw = copy.deepcopy(RAW)
    for c in raw["can"]["channels"]:
        c["interface"] = "virtual"
    cfg = can_config(validate_robot_file(raw, lambda loc: "robot.toml"))
    ns = f"lc{next(_ns)}-{time.monotonic_ns()}-"
    dev = Responder(cfg, ns)
    buses = open_buses(cfg, "virtual", ns)
    record, pacer = Record(), Pacer()
    life = DriveLifecycle(ActuatorBus(cfg, buses), JOINTS, LIMITS, pacer, record)
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            dev.service(timeout=0.001)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    yield life, dev, record, pacer
    stop.set()
    th.join()
    dev.shutdown()
    for b in buses.values():
        b.shutdown()


def cycle(life: DriveLifecycle, expect: Expect, since: float = 0.0):
    """One bus cycle as the loop runs it: SYNC, feedback, the checks, setpoints = actual position."""
    bus = life.bus
    bus.send_sync()
    fb = bus.collect(time.monotonic() + 0.05)
    fault = life.check(fb, expect, life.clock.time_s, since)
    bus.send_setpoints(fb.position.copy(), np.zeros(fb.n), np.zeros(fb.n))
    life.clock.wait_next()
    return fb, fault


def enabled(life: DriveLifecycle):
    life.start(enable=True)
    for _ in range(20):
        fb, fault = cycle(life, Expect.ENABLING)
        assert fault is None
        if life.all_enabled:
            return fb
    raise AssertionError(f"not enabled: {[State(int(v)).name for v in fb.state]}")


def test_start_runs_the_cia402_enable_sequence_and_the_checks_pass(rig):
    life, dev, _, _ = rig
    fb = enabled(life)
    assert life.nmt_started and life.seen_feedback
    assert (fb.state == int(State.OPERATION_ENABLED)).all()
    assert dev.nmt_log[0][1:] == (int(NmtCommand.START), 0)
    for i in range(len(JOINTS)):
        assert dev.controlwords[i][:3] == [0x06, 0x07, 0x0F]  # shutdown, switch on, enable
    for _ in range(3):
        assert cycle(life, Expect.ENABLED)[1] is None


def test_a_limp_start_makes_the_nodes_report_but_never_enables(rig):
    life, dev, _, _ = rig
    life.start(enable=False)
    for _ in range(5):
        fb, fault = cycle(life, Expect.NOTHING)
        assert fault is None
    assert fb.fresh.all() and not life.all_enabled
    assert not (fb.state == int(State.OPERATION_ENABLED)).any()
    assert all(0x0F not in words for words in dev.controlwords.values())


def test_a_drive_in_fault_while_enabling_is_named(rig):
    life, dev, _, _ = rig
    dev.fault(2)
    life.start(enable=True)
    for _ in range(10):
        _, fault = cycle(life, Expect.ENABLING)
        if fault is not None:
            break
    assert fault is not None and fault.source == f"drive {JOINTS[2]}"
    assert "FAULT while enabling" in fault.reason


def test_the_enable_timeout_counts_from_since(rig):
    life, _, _, _ = rig
    life.start(enable=True)
    bus = life.bus
    bus.send_sync()
    fb = bus.collect(time.monotonic() + 0.05)  # the first answer: no drive is enabled yet, none in FAULT
    assert fb.fresh.all() and not life.all_enabled
    since, timeout = 3.0, LIMITS.enable_timeout_s
    assert life.check(fb, Expect.ENABLING, since + 0.9 * timeout, since) is None
    fault = life.check(fb, Expect.ENABLING, since + 1.1 * timeout, since)
    assert fault.source == "drives" and fault.reason.startswith(f"not enabled within {timeout} s: ")
    assert all(j in fault.reason for j in JOINTS)
    assert life.check(fb, Expect.NOTHING, since + 1.1 * timeout, since) is None


def test_stale_feedback_beyond_the_budget_is_a_fault_naming_the_drive(rig):
    life, dev, _, _ = rig
    enabled(life)
    dev.silent.add(4)
    faults = [cycle(life, Expect.ENABLED)[1] for _ in range(LIMITS.stale_budget_cycles)]
    assert faults[:-1] == [None] * (LIMITS.stale_budget_cycles - 1)
    assert faults[-1].source == "feedback" and JOINTS[4] in faults[-1].reason
    assert f"budget {LIMITS.stale_budget_cycles}" in faults[-1].reason


def test_a_drive_that_leaves_operation_enabled_is_a_fault_only_when_enabled_is_expected(rig):
    life, dev, _, _ = rig
    enabled(life)
    dev.fault(3)
    fb, fault = cycle(life, Expect.NOTHING)
    assert fault is None and fb.state[3] == int(State.FAULT)
    _, fault = cycle(life, Expect.ENABLED)
    assert fault.source == f"drive {JOINTS[3]}" and "left operation enabled: now FAULT" in fault.reason


def test_safe_stop_quick_stops_every_drive_until_confirmed(rig):
    life, dev, record, _ = rig
    enabled(life)
    n_nmt = len(dev.nmt_log)
    assert life.safe_stop(lambda *f: pytest.fail(f"fault during the stop: {f}")) is True
    assert record.notes["quick_stop_confirmed"] is True
    assert record.notes["quick_stop_unconfirmed_drives"] == []
    assert record.notes["quick_stop_drives"] == {j: "confirmed QUICK_STOP_ACTIVE" for j in JOINTS}
    assert all(0x02 in words for words in dev.controlwords.values())  # the quick-stop controlword
    assert all(d["sm"].state is State.QUICK_STOP_ACTIVE for d in dev.drives)
    assert len(dev.nmt_log) == n_nmt and "nmt_stop_sent" not in record.notes and not record.faults


def test_a_drive_that_never_confirms_gets_nmt_stop_within_the_bounds(rig):
    life, dev, record, pacer = rig
    enabled(life)
    dev.silent.add(5)  # its last fresh frame said OPERATION_ENABLED: a stale state proves nothing
    node = life.bus.cfg.drives[5].node_id
    t0, k0 = time.monotonic(), pacer.index
    assert life.safe_stop(lambda *f: None) is False
    wall = time.monotonic() - t0
    # At most SAFE_STOP_S of cycles (at least SAFE_STOP_CYCLES), at most SAFE_STOP_WALL_S of wall time
    # (plus one cycle's wait and the NMT stop).
    assert pacer.index - k0 <= max(SAFE_STOP_CYCLES, round(SAFE_STOP_S / pacer.period_s))
    assert wall < SAFE_STOP_WALL_S + 0.5
    assert record.notes["quick_stop_confirmed"] is False
    assert record.notes["quick_stop_unconfirmed_drives"] == [JOINTS[5]]
    assert record.notes["quick_stop_drives"][JOINTS[5]] == "NOT confirmed, last seen OPERATION_ENABLED"
    assert record.notes["nmt_stop_sent"] == {JOINTS[5]: node}
    until = time.monotonic() + 1.0  # the drives' thread takes the frame when it next looks
    while dev.drives[5]["nmt"] is not cia402.NmtState.STOPPED and time.monotonic() < until:
        time.sleep(0.001)
    assert dev.drives[5]["nmt"] is cia402.NmtState.STOPPED
    stops = [(c, n) for _, c, n in dev.nmt_log if c == int(NmtCommand.STOP)]
    assert stops and set(stops) == {(int(NmtCommand.STOP), node)}  # only its node, on each channel
    (_, source, reason), *rest = record.faults
    assert source == "drives" and JOINTS[5] in reason and "NMT stop sent" in reason and not rest


def test_a_safe_stop_before_nmt_start_sends_nothing(rig):
    life, dev, record, _ = rig
    assert life.safe_stop(lambda *f: None) is True
    assert record.notes["quick_stop_drives"] == {j: "confirmed never started (pre-operational)" for j in JOINTS}
    time.sleep(0.01)
    assert dev.nmt_log == [] and dev.controlwords == {}


def test_a_bus_that_fails_during_the_safe_stop_is_reported_never_raised(rig):
    life, _, record, _ = rig
    enabled(life)

    def broken() -> None:
        raise OSError("the link went down")

    life.bus.send_sync = broken
    assert life.safe_stop(lambda *f: None) is False
    assert record.notes["quick_stop_confirmed"] is False
    (_, source, reason), *_ = record.faults
    assert source == "bus" and "the link went down" in reason
