"""The viewer layout sent with every recording and live stream (a Rerun blueprint).

What an engineer watching a walk arranges by hand: on the left the robot in 3-D (the camera
follows the torso), the ZMP against its support bounds, the loop mode and the six drives' CiA 402
states as named lanes, and the event log; on the right joint angle against setpoint and torque
against its limits for each joint (left leg on the top row, right leg below), then the ground
reaction of each foot, the CLF value V and its relaxation δ (paper eq. 22), the QP solve time and
the loop's cycle time against its period. Entity paths are those of docs/telemetry.md.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

# Side view of the sagittal plane (x forward, z up), from the robot's right (-y), a little above hip height.
EYE_OFFSET = (0.35, -2.6, 0.55)
LOOK_AT = (0.15, 0.0, 0.45)


def _series(name: str, origin: str | None = None, contents: Sequence[str] | None = None) -> rrb.TimeSeriesView:
    if contents is not None:
        return rrb.TimeSeriesView(name=name, origin="/", contents=list(contents))
    return rrb.TimeSeriesView(name=name, origin=origin)


def default_blueprint(joint_names: Sequence[str], torso_path: str) -> rrb.Blueprint:
    """The layout for a robot with these joints; `torso_path` is the entity the 3-D camera follows."""
    robot = rrb.Spatial3DView(
        name="AMBER 3 (estimate)",
        origin="/world",
        eye_controls=rrb.EyeControls3D(
            position=EYE_OFFSET, look_target=LOOK_AT, eye_up=(0.0, 0.0, 1.0), tracking_entity="/" + torso_path
        ),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.1),
    )
    left = rrb.Vertical(
        robot,
        _series("ZMP and support bounds (m)", "/zmp"),
        rrb.StateTimelineView(name="loop mode and drive states", origin="/", contents=["/loop/mode", "/drives/**"]),
        rrb.TextLogView(name="events", origin="/events"),
        row_shares=[3.4, 1.5, 2.9, 1.1],
    )
    angles = rrb.Grid(*[_series(f"{j} q vs q_d (rad)", f"/joints/{j}/q") for j in joint_names], grid_columns=3)
    torques = rrb.Grid(*[_series(f"{j} torque (N·m)", f"/joints/{j}/torque") for j in joint_names], grid_columns=3)
    lower = rrb.Horizontal(
        _series("GRF left foot", "/grf/left"),
        _series("GRF right foot", "/grf/right"),
        _series("CLF V and δ", "/clf"),
        _series("QP solve (µs)", "/qp/solve_time_us"),
        _series("loop cycle vs period (µs)", contents=["/loop/cycle_time_us", "/loop/period_us"]),
    )
    right = rrb.Vertical(angles, torques, lower, row_shares=[2.0, 2.0, 1.3])
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2.0, 3.0]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time"),
        auto_views=False,
    )


class BlueprintSender:
    """Sends one layout to many streams (the recording's segments, a live viewer) through one
    blueprint stream of its own.

    `RecordingStream.send_blueprint` builds a new blueprint stream on every call, and rerun 0.41
    leaves two native threads behind for each (after the stream is gone); a segment every 0.5 s
    would grow a long run by thousands. This does what `rerun.sinks.send_blueprint` does with one
    stream: a fresh memory sink, the layout logged into it, its storage sent. It uses rerun's
    internals (`bindings.new_blueprint`, `Blueprint._log_to_stream`, `bindings.send_blueprint`;
    pyproject pins rerun-sdk < 0.42); where they are missing it falls back to `send_blueprint`.
    """

    def __init__(self, application_id: str, blueprint: rrb.Blueprint) -> None:
        self.blueprint = blueprint
        self._stream = None
        try:
            from rerun import bindings
            from rerun.recording_stream import RecordingStream

            self._bindings = bindings
            self._stream = RecordingStream._from_native(
                bindings.new_blueprint(
                    application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True
                )
            )
        except (ImportError, AttributeError, TypeError):
            self._stream = None

    def send(self, rec) -> None:
        """The layout into `rec` (made active and default for its application)."""
        s = self._stream
        if s is None or not hasattr(self.blueprint, "_log_to_stream"):
            rec.send_blueprint(self.blueprint, make_active=True, make_default=True)
            return
        memory = s.memory_recording()  # a new sink first: what is logged next is this send's alone
        s.set_time("blueprint", sequence=0)
        self.blueprint._log_to_stream(s)
        s.flush()
        self._bindings.send_blueprint(memory.storage, True, True, recording=rec.to_native())
