"""The loop's one observer: after the setpoints are sent, a snapshot to telemetry (Rerun) and the
ops state (Zenoh), never blocking the tick (docs/telemetry.md, docs/ops.md).

Telemetry gets every tick's snapshot (preallocated, filled in place; the recorder's ring never
blocks); ops gets its state at ~OPS_STATE_STRIDE_HZ (its publisher sends the latest) and a status
dict on every transition or announcement.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from amber_hil.controller.types import ControlResult
from amber_hil.drivers.feedback import JointFeedback
from amber_hil.loop import cycle_profile
from amber_hil.loop.modes import Mode
from amber_hil.robot.description import N_BASE

if TYPE_CHECKING:
    from amber_hil.loop.cycle_profile import CycleProfile
    from amber_hil.loop.hil_loop import HilLoop
    from amber_hil.ops.server import OpsServer
    from amber_hil.telemetry.quiet import QuietWindow
    from amber_hil.telemetry.recorder import TelemetryRecorder

MODE_CODES = {m: i for i, m in enumerate(Mode)}
MODE_NAMES = {i: m.value for m, i in MODE_CODES.items()}
# qp_status codes of the telemetry snapshot and the ops state.
QP_NONE, QP_SOLVED, QP_RELAXED, QP_FALLBACK, QP_FAULT = -1, 0, 1, 2, 3
OPS_STATE_STRIDE_HZ = 100.0  # the ops state is filled at ~100 Hz (the publisher sends the latest)
QUIET_MARGIN_FRACTION = 0.25  # of the period: telemetry's window ends this long before the next SYNC


def qp_code(r: ControlResult) -> int:
    if r.fallback:
        return QP_FALLBACK
    if not r.solved:
        return QP_FAULT
    return QP_RELAXED if r.status.startswith("zmp-relaxed") else QP_SOLVED


class Observer:
    def __init__(
        self,
        telemetry: TelemetryRecorder | None,
        ops: OpsServer | None,
        period_s: float,
        bus_load_pct: np.ndarray,
        quiet: QuietWindow | None = None,
    ) -> None:
        self.telemetry = telemetry
        self.quiet = quiet
        # The window closes this long before the next SYNC: room for a Rerun call begun at its end.
        self._quiet_margin_s = QUIET_MARGIN_FRACTION * period_s
        self.ops = ops
        self.snap = telemetry.new_snapshot() if telemetry is not None else None
        self._bus_load = bus_load_pct
        if ops is not None:
            from amber_hil.ops.state import new_state

            self.ops_state = new_state()
            self._ops_stride = max(1, int(round(1.0 / (period_s * OPS_STATE_STRIDE_HZ))))

    def event(self, t: float, text: str, level: str = "INFO") -> None:
        if self.telemetry is not None:
            self.telemetry.event(t, text, level)

    def tick_starts(self) -> None:
        """Before the SYNC: from here to `observe`, telemetry keeps off the GIL (telemetry.quiet)."""
        if self.quiet is not None:
            self.quiet.close()

    def loop_ended(self) -> None:
        """No more ticks: telemetry may drain at its own pace."""
        if self.quiet is not None:
            self.quiet.release()

    def observe(self, loop: HilLoop, t: float, fb: JointFeedback, prof: CycleProfile | None = None) -> None:
        """After the setpoints of tick `loop.tick` went out (`prof`: marks TELEMETRY and OPS)."""
        plan = loop.behaviour.plan()
        if self.snap is not None:
            self._record(loop, t, fb, plan)
        if prof is not None:
            prof.mark(cycle_profile.TELEMETRY)
        if self.ops is not None and loop.tick % self._ops_stride == 0:
            self._publish(loop, t, fb, plan)
        if prof is not None:
            prof.mark(cycle_profile.OPS)
        if self.quiet is not None:
            self.quiet.open_until(loop.clock.deadline() - self._quiet_margin_s)

    def status(self, loop: HilLoop) -> None:
        """The ops status (on a transition or an announcement)."""
        if self.ops is not None:
            self.ops.set_status(_status(loop))

    def _record(self, loop: HilLoop, t: float, fb: JointFeedback, r: ControlResult | None) -> None:
        snap, sp, contacts = self.snap, loop.setpoints, loop.contacts
        snap.t[...] = t
        snap.tick[...] = loop.tick
        snap.mode[...] = MODE_CODES[loop.modes.mode]
        snap.q[:] = loop.state.q
        snap.v[:] = loop.state.v
        snap.q_desired[:] = sp.position
        snap.v_desired[:] = sp.velocity
        snap.torque_actual[:] = fb.torque
        snap.drive_state[:] = fb.state
        snap.cycle_s[...] = loop.cycle_us * 1e-6
        snap.overrun[...] = loop.overrun
        snap.bus_load[:] = self._bus_load
        # No force sensors: GRFs and the measured ZMP are estimated from the drives' torques
        # (loop.contact); the plant's true CoP is in its own summary.
        snap.grf[:] = contacts.force
        snap.zmp_measured[...] = contacts.zmp()
        if r is not None:
            snap.torque_desired[:] = r.torque
            snap.zmp_bounds[:] = r.zmp_bounds
            n = min(len(r.com_plan), len(snap.com_plan))
            snap.com_plan[:n] = r.com_plan[:n]
            snap.zmp_plan[:n] = r.zmp_plan[:n]
            snap.zmp_planned[...] = r.zmp_plan[0] if len(r.zmp_plan) else np.nan
            snap.clf_v[...] = r.clf_value
            snap.clf_delta[...] = r.clf_relaxation
            snap.qp_solve_s[...] = r.solve_time_s
            snap.qp_status[...] = qp_code(r)
        else:
            # hold / limp / before the walk: the drives' own PD law, nothing planned.
            snap.torque_desired[:] = fb.torque
            snap.qp_status[...] = QP_NONE
            for name in ("zmp_planned", "zmp_bounds", "com_plan", "zmp_plan"):
                getattr(snap, name)[...] = np.nan
        self.telemetry.record(snap)

    def _publish(self, loop: HilLoop, t: float, fb: JointFeedback, r: ControlResult | None) -> None:
        m = self.ops_state
        m["estop"] = loop.estop_taken
        m["mode"] = MODE_CODES[loop.modes.mode]
        m["tick"] = loop.tick
        m["t"] = t
        m["steps_completed"] = loop.steps_completed
        m["overruns"] = loop.clock.overruns
        m["base"][:] = loop.state.q[:N_BASE]
        m["base_velocity"][:] = loop.state.v[:N_BASE]
        m["q"][:] = loop.state.q[N_BASE:]
        m["cycle_us"] = loop.cycle_us
        if r is not None:
            m["torque"][:] = r.torque
            lo, hi = r.zmp_bounds
            m["zmp_margin"] = min(r.zmp - lo, hi - r.zmp) if hi > lo else np.nan
            m["clf_v"] = r.clf_value
            m["qp_status"] = qp_code(r)
        else:
            m["torque"][:] = fb.torque
            m["zmp_margin"] = np.nan
            m["clf_v"] = np.nan
            m["qp_status"] = QP_NONE
        self.ops.publish_state(m)


def _status(loop: HilLoop) -> dict[str, Any]:
    last = loop.modes.history[-1] if loop.modes.history else None
    b = loop.behaviour
    return {
        "mode": loop.modes.mode.value,
        "since_s": round(loop.mode_since, 6),
        "reason": last.reason if last else "",
        "controller": b.name,
        "steps_completed": loop.steps_completed,
        "steps_requested": b.steps().requested,
        "faults": [{"time": f.time, "source": f.source, "reason": f.reason} for f in loop.summary.faults],
        "gait_sets": [e.as_dict() for e in loop.gait_sets],
        "waiting_for_start": loop.modes.mode is Mode.STANDING and b.accepts_gait and not loop.start_requested,
    }
