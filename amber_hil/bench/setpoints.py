"""What the Ruckig filter costs in torque tracking, and what it costs in time (docs/design.md §3).

Three synthetic 1 kHz u*/state streams from the model (``hold``, ``swing``, ``steps``; no controller
needed, nothing recorded) go through `SetpointConverter` in both modes, with and without
`SetpointSmoother`; the drive law τ = K_p(q_d − q) + K_d(q̇_d − q̇) + τ_off is compared with u*
``at_tick`` (at the state the setpoint was computed from) and as the ``period_mean`` over the period.
`reset_at_state` measures resetting the filter to the joint state instead of the first setpoint.
The streams and measures in full: docs/performance.md, "What `bench solvers` and `bench setpoints`
run".
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from amber_hil.bench import main, percentiles_us

NAME = "setpoints"
DESCRIPTION = "torque -> setpoints: torque tracking error with/without the Ruckig filter, filter update time"

DT = 0.001
SUBSTEPS = 8  # samples of the joint motion inside one period for the period-mean torque


@dataclass
class Stream:
    """Joint-side samples of one stream: q, v, q̈ (n, 6), u* (n, 6), and the joint motion as a function of t."""

    t: np.ndarray
    q: np.ndarray  # full (n, 9)
    v: np.ndarray
    a: np.ndarray
    u: np.ndarray
    joints_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # t (m,) -> q_j, v_j (m, 6)


def _hold_torque(robot, q):
    from amber_hil.robot.model_terms import ModelTerms, compute_terms

    terms = compute_terms(robot, robot.new_data(), q, np.zeros(robot.nv), ModelTerms.empty(robot))
    A = np.hstack([robot.actuation, terms.sole_jacobian["left"].T, terms.sole_jacobian["right"].T])
    x = np.linalg.lstsq(A, terms.H, rcond=None)[0]
    return x[:6]


def _constant(robot, seconds, u_of_t):
    q0 = robot.squat_configuration()
    t = np.arange(int(round(seconds / DT))) * DT
    n = len(t)
    u = np.array([u_of_t(tk) for tk in t])

    def joints_at(ts):
        return np.tile(q0[3:], (len(ts), 1)), np.zeros((len(ts), 6))

    return Stream(t, np.tile(q0, (n, 1)), np.zeros((n, 9)), np.zeros((n, 9)), u, joints_at)


def hold_stream(robot, seconds):
    u0 = _hold_torque(robot, robot.squat_configuration())
    return _constant(robot, seconds, lambda t: u0)


def steps_stream(robot, seconds):
    u0 = _hold_torque(robot, robot.squat_configuration())
    signs = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    return _constant(robot, seconds, lambda t: u0 + 5.0 * signs * (1.0 if int(t / 0.25) % 2 else -1.0))


def swing_stream(robot, seconds):
    import pinocchio as pin

    from amber_hil.robot.model_terms import ModelTerms, compute_terms, frame_pitch

    q0 = robot.squat_configuration()
    amp = np.array([0.05, 0.08, 0.05, 0.30, 0.40, 0.20])  # left (stance) hip, knee, ankle; right (swing)
    omega = 2 * np.pi * np.array([0.5, 0.5, 0.5, 0.5, 1.0, 0.5])
    phase = np.array([0.0, 0.0, 0.0, 0.0, -np.pi / 2, 0.0])

    def joints_at(ts):
        arg = omega * ts[:, None] + phase
        return q0[3:] + amp * np.sin(arg) - amp * np.sin(phase), amp * omega * np.cos(arg)

    t = np.arange(int(round(seconds / DT))) * DT
    n = len(t)
    qj, vj = joints_at(t)
    aj = -amp * omega**2 * np.sin(omega * t[:, None] + phase)
    data = robot.new_data()
    terms = ModelTerms.empty(robot)
    sole = robot.sole_frame["left"]
    Q, V, A, U = np.zeros((n, 9)), np.zeros((n, 9)), np.zeros((n, 9)), np.zeros((n, 6))
    for k in range(n):
        q = np.zeros(9)
        q[3:] = qj[k]
        pin.framesForwardKinematics(robot.model, data, q)
        q[2] = -frame_pitch(data, sole)  # pitch joints add up: this puts the stance sole flat
        pin.framesForwardKinematics(robot.model, data, q)
        s = data.oMf[sole].translation
        q[0], q[1] = -s[0], -s[2]  # stance sole at (0, 0)
        v = np.zeros(9)
        v[3:] = vj[k]
        compute_terms(robot, data, q, v, terms)
        J = terms.sole_jacobian["left"]
        v[:3] = np.linalg.solve(J[:, :3], -J[:, 3:] @ vj[k])  # eq. (11): the sole at rest
        compute_terms(robot, data, q, v, terms)
        a = np.zeros(9)
        a[3:] = aj[k]
        a[:3] = np.linalg.solve(J[:, :3], -J[:, 3:] @ aj[k] - terms.sole_drift["left"])  # eq. (13)
        # eq. (2): D q̈ + H = B u + J_hᵀ F, 9 equations for u (6) and F (3).
        x = np.linalg.solve(np.hstack([robot.actuation, J.T]), terms.D @ a + terms.H)
        Q[k], V[k], A[k], U[k] = q, v, a, x[:6]
    return Stream(t, Q, V, A, U, joints_at)


def track(robot, stream, mode, smoothing, reset_at_state=False):
    """Setpoints for the whole stream; returns (position, velocity, offset) (n, 6) and filter times (s)."""
    from amber_hil.config import load_robot_file
    from amber_hil.controller.setpoints import SetpointConfig, SetpointConverter, drive_gains
    from amber_hil.controller.smoothing import SetpointSmoother
    from amber_hil.controller.types import ControlResult, RobotState, Setpoints

    conv = SetpointConverter(robot, drive_gains(robot, load_robot_file().drives), DT, SetpointConfig(mode=mode))
    smoother = SetpointSmoother(smoothing, DT) if smoothing is not None else None
    state, result, sp = RobotState(), ControlResult(), Setpoints()
    n = len(stream.t)
    P, Vd, T = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 6))
    filter_s, convert_s = np.zeros(n), np.zeros(n)
    clock = time.perf_counter
    for k in range(n):
        state.t = stream.t[k]
        state.q[:] = stream.q[k]
        state.v[:] = stream.v[k]
        result.acceleration[:] = stream.a[k]
        result.torque[:] = stream.u[k]
        t0 = clock()
        conv.convert(state, result, sp)
        t1 = clock()
        if smoother is not None:
            if k == 0:
                if reset_at_state:
                    smoother.reset(stream.q[0, 3:], stream.v[0, 3:])
                else:
                    smoother.reset(sp.position, sp.velocity)
            t1 = clock()
            smoother.filter(sp)
            filter_s[k] = clock() - t1
        convert_s[k] = t1 - t0
        P[k], Vd[k], T[k] = sp.position, sp.velocity, sp.torque_offset
    extra = {
        "clamps": int(conv.clamp_counts.sum()),
        "failures": smoother.failures if smoother is not None else 0,
        "velocity_clips": int(smoother.velocity_clip_counts.sum()) if smoother is not None else 0,
    }
    return (P, Vd, T), filter_s, convert_s, extra


def torque_errors(kp, kd, stream, setpoints):
    """(at_tick, period_mean) torque minus u*, each (n, 6)."""
    P, Vd, T = setpoints
    at_tick = kp * (P - stream.q[:, 3:]) + kd * (Vd - stream.v[:, 3:]) + T - stream.u
    mean = np.zeros_like(at_tick)
    for i in range(SUBSTEPS):
        qj, vj = stream.joints_at(stream.t + (i + 0.5) * DT / SUBSTEPS)
        mean += kp * (P - qj) + kd * (Vd - vj) + T
    return at_tick, mean / SUBSTEPS - stream.u


def run(args: argparse.Namespace) -> dict[str, float]:
    from amber_hil.config import load_robot, load_robot_file
    from amber_hil.controller.setpoints import drive_gains
    from amber_hil.controller.smoothing import SmoothingConfig

    robot = load_robot()
    kp, kd = drive_gains(robot, load_robot_file().drives)
    seconds = 0.5 if args.quick else args.setpoints_seconds
    limits = {
        f"max_{name}": value
        for name in ("velocity", "acceleration", "jerk")
        if (value := getattr(args, f"setpoints_max_{name}")) is not None
    }
    smoothing = SmoothingConfig(**limits)
    streams = {
        "hold": hold_stream(robot, seconds),
        "swing": swing_stream(robot, 2 * seconds),
        "steps": steps_stream(robot, seconds),
    }
    out: dict[str, float] = {
        "filter_max_acceleration_rad_s2": smoothing.max_acceleration[0],
        "filter_max_jerk_rad_s3": smoothing.max_jerk[0],
        "swing_qdd_abs_max_rad_s2": float(np.abs(streams["swing"].a[:, 3:]).max()),
        "swing_u_abs_max_nm": float(np.abs(streams["swing"].u).max()),
    }
    filter_times: list[float] = []
    convert_times: list[float] = []
    for sname, stream in streams.items():
        for mode in ("setpoints", "feedforward"):
            for label, cfg in (("raw", None), ("ruckig", smoothing)):
                sp, fs, cs, extra = track(robot, stream, mode, cfg)
                convert_times.extend(cs)
                if cfg is not None:
                    filter_times.extend(fs)
                    out[f"{sname}_{mode}_ruckig_failures_count"] = extra["failures"]
                out[f"{sname}_{mode}_{label}_clamps_count"] = extra["clamps"]
                for measure, err in zip(("at_tick", "period_mean"), torque_errors(kp, kd, stream, sp)):
                    rms = np.sqrt(np.mean(err**2, axis=0))
                    peak = np.abs(err).max(axis=0)
                    key = f"{sname}_{mode}_{label}_{measure}"
                    out[f"{key}_worst_joint_rms_nm"] = float(rms.max())
                    out[f"{key}_worst_joint_max_nm"] = float(peak.max())
                    if mode == "setpoints" and label == "ruckig" and measure == "at_tick":
                        for j, joint in enumerate(robot.joint_names):
                            out[f"{key}_{joint}_rms_nm"] = float(rms[j])
                            out[f"{key}_{joint}_max_nm"] = float(peak[j])
    sp, _, _, _ = track(robot, streams["hold"], "setpoints", smoothing, reset_at_state=True)
    err = torque_errors(kp, kd, streams["hold"], sp)[0]
    out["hold_setpoints_ruckig_reset_at_state_worst_joint_max_nm"] = float(np.abs(err).max())
    settled = np.nonzero(np.abs(err).max(axis=1) > 0.1)[0]
    out["hold_setpoints_ruckig_reset_at_state_settle_ms"] = float((settled[-1] + 1) * DT * 1e3) if len(settled) else 0.0
    out.update(percentiles_us(filter_times, "filter_update"))
    out.update(percentiles_us(convert_times, "convert"))
    return out


def add_arguments(parser) -> None:
    parser.add_argument(
        "--setpoints-seconds",
        type=float,
        default=2.0,
        help="length of the hold and steps streams; the swing runs twice as long (default 2)",
    )
    for name, unit in (("velocity", "rad/s"), ("acceleration", "rad/s^2"), ("jerk", "rad/s^3")):
        parser.add_argument(
            f"--setpoints-max-{name}",
            type=float,
            default=None,
            help=f"filter limit, {unit} (default: SmoothingConfig's)",
        )


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
