"""The per-tick telemetry snapshot: one table of fields, one numpy structured dtype.

The loop fills one preallocated `Snapshot` in place each tick and hands it to
`TelemetryBuffer.record`, which copies the whole row into the ring with a single structured-array
assignment (no per-field Python work, no allocation). Adding a field is one line in
`snapshot_fields`: its name, dtype, shape and where it is plotted; the recorder logs every field that
names plots without further code (the 3-D robot, the MPC plans and the state lanes are drawn from
`q`, `com_plan`, `zmp_plan`, `mode` and `drive_state` by the recorder itself).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# The planar base occupies q[0:3] and v[0:3] (x, z, pitch); the six joints follow in model order.
BASE_NAMES = ("x", "z", "pitch")
N_BASE = len(BASE_NAMES)
GRF_NAMES = ("Fx", "Fz", "tau_y")
FEET = ("left", "right")


@dataclass(frozen=True)
class Series:
    """Columns [start, stop) of a field logged as scalar series at `path` (scaled by `scale`)."""

    path: str
    start: int
    stop: int
    names: tuple[str, ...]
    scale: float = 1.0


@dataclass(frozen=True)
class Field:
    name: str
    dtype: str
    shape: tuple[int, ...]
    unit: str
    doc: str
    plots: tuple[Series, ...] = ()

    @property
    def width(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1


def _per_item(template: str, offset: int, items: Sequence[str], leaf: str, scale: float = 1.0) -> tuple[Series, ...]:
    """One single-column series per item (joint, drive, channel): template holds '{item}'."""
    return tuple(
        Series(template.format(item=item), offset + i, offset + i + 1, (leaf,), scale) for i, item in enumerate(items)
    )


def snapshot_fields(joint_names: Sequence[str], channel_names: Sequence[str], horizon: int) -> tuple[Field, ...]:
    """The snapshot layout. Sizes come from the robot (6 joints), the CAN layout and the MPC horizon."""
    nj, nc = len(joint_names), len(channel_names)
    j = tuple(joint_names)
    return (
        Field("t", "f8", (), "s", "simulated time of the tick (timeline sim_time)"),
        Field("tick", "i8", (), "1", "tick counter (timeline tick)"),
        Field("mode", "i2", (), "1", "loop mode code (drawn by name as the state lane loop/mode)"),
        Field(
            "q",
            "f8",
            (N_BASE + nj,),
            "m, rad",
            "estimated generalized position (x, z, pitch, joints)",
            (Series("base/q", 0, N_BASE, BASE_NAMES),) + _per_item("joints/{item}/q/actual", N_BASE, j, "actual"),
        ),
        Field(
            "v",
            "f8",
            (N_BASE + nj,),
            "m/s, rad/s",
            "estimated generalized velocity",
            (Series("base/v", 0, N_BASE, BASE_NAMES),) + _per_item("joints/{item}/v/actual", N_BASE, j, "actual"),
        ),
        Field(
            "q_desired",
            "f8",
            (nj,),
            "rad",
            "joint position setpoints",
            _per_item("joints/{item}/q/desired", 0, j, "desired"),
        ),
        Field(
            "v_desired",
            "f8",
            (nj,),
            "rad/s",
            "joint velocity setpoints",
            _per_item("joints/{item}/v/desired", 0, j, "desired"),
        ),
        Field(
            "torque_desired",
            "f8",
            (nj,),
            "N*m",
            "QP torques u*",
            _per_item("joints/{item}/torque/desired", 0, j, "desired"),
        ),
        Field(
            "torque_actual",
            "f8",
            (nj,),
            "N*m",
            "torques reported by the drives",
            _per_item("joints/{item}/torque/actual", 0, j, "actual"),
        ),
        Field(
            "grf",
            "f8",
            (2 * len(GRF_NAMES),),
            "N, N*m",
            "ground reaction per foot (Fx, Fz, tau_y), left then right",
            tuple(Series(f"grf/{foot}", 3 * i, 3 * i + 3, GRF_NAMES) for i, foot in enumerate(FEET)),
        ),
        Field("zmp_measured", "f8", (), "m", "ZMP from measured GRFs", (Series("zmp/measured", 0, 1, ("measured",)),)),
        Field("zmp_planned", "f8", (), "m", "ZMP the MPC plans for now", (Series("zmp/planned", 0, 1, ("planned",)),)),
        Field(
            "zmp_bounds",
            "f8",
            (2,),
            "m",
            "support-polygon bounds (lower, upper)",
            (Series("zmp/bounds", 0, 2, ("lower", "upper")),),
        ),
        Field(
            "com_plan",
            "f8",
            (horizon,),
            "m",
            "MPC COM x plan over the horizon (drawn as world/mpc/com_plan; its first sample, one MPC "
            "sample time ahead, also as the series com/planned)",
            (Series("com/planned", 0, 1, ("planned",)),),
        ),
        Field("zmp_plan", "f8", (horizon,), "m", "MPC ZMP plan over the horizon (drawn as world/mpc/zmp_plan)"),
        Field("clf_v", "f8", (), "1", "CLF value V", (Series("clf/V", 0, 1, ("V",)),)),
        Field("clf_delta", "f8", (), "1", "CLF relaxation delta", (Series("clf/delta", 0, 1, ("delta",)),)),
        Field("qp_solve_s", "f8", (), "s", "QP solve time", (Series("qp/solve_time_us", 0, 1, ("solve",), 1e6),)),
        Field("qp_status", "i2", (), "1", "QP status code", (Series("qp/status", 0, 1, ("status",)),)),
        Field("cycle_s", "f8", (), "s", "loop cycle time", (Series("loop/cycle_time_us", 0, 1, ("cycle",), 1e6),)),
        Field("overrun", "u1", (), "1", "1 when this tick missed its deadline (cumulative count in loop/overruns)"),
        Field(
            "drive_state",
            "i2",
            (nj,),
            "1",
            "CiA 402 state code per drive, joint order (drawn by name as the state lanes drives/{joint}/state)",
        ),
        Field(
            "bus_load",
            "f8",
            (nc,),
            "%",
            "bus load per CAN channel",
            _per_item("can/{item}/load_pct", 0, tuple(channel_names), "load"),
        ),
    )


def snapshot_dtype(fields: Sequence[Field]) -> np.dtype:
    return np.dtype([(f.name, f.dtype, f.shape) for f in fields])


class Snapshot:
    """One tick's values, filled in place by the loop.

    `snap.values` is a 0-d structured array; `snap.q` etc. are views into it, so `snap.q[:] = q`
    (or `np.copyto(snap.q, q)`) writes without allocating. Scalar fields are 0-d views: write them
    with `snap.t[...] = t` or `snap.set("t", t)`.
    """

    __slots__ = ("values", "_views")

    def __init__(self, dtype: np.dtype) -> None:
        self.values = np.zeros((), dtype=dtype)
        self._views = {name: self.values[name] for name in dtype.names}

    def __getattr__(self, name: str) -> np.ndarray:
        try:
            return self._views[name]
        except KeyError:
            raise AttributeError(f"snapshot has no field {name!r}; the fields are {', '.join(self._views)}") from None

    def set(self, name: str, value) -> None:
        self._views[name][...] = value
