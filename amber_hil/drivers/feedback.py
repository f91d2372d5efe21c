"""`JointFeedback`: one cycle of drive and IMU feedback, preallocated and filled in place.

Arrays are in the model's joint order, joint side, SI (rad, rad/s, N·m). A drive whose frames did not
all arrive by the deadline keeps its previous values and has `fresh[i] = False`.
"""

from __future__ import annotations

import numpy as np


class JointFeedback:
    __slots__ = (
        "n",
        "position",
        "velocity",
        "torque",
        "statusword",
        "state",
        "fresh",
        "stamp",
        "stale_cycles",
        "nmt_state",
        "emcy_code",
        "emcy_time",
        "emcy_count",
        "rejected",
        "imu_emcy_code",
        "imu_emcy_count",
        "imu_emcy_time",
        "imu_pitch",
        "imu_rate",
        "imu_fresh",
        "imu_stamp",
        "cycle",
    )

    def __init__(self, n: int = 6) -> None:
        self.n = n
        self.position = np.zeros(n)
        self.velocity = np.zeros(n)
        self.torque = np.zeros(n)
        self.statusword = np.zeros(n, dtype=np.uint16)
        self.state = np.full(n, -1, dtype=np.int8)  # drivers.cia402.State values; -1 unknown
        self.fresh = np.zeros(n, dtype=bool)
        self.stamp = np.full(n, np.nan)  # monotonic time of the last complete feedback
        self.stale_cycles = np.zeros(n, dtype=np.int64)  # consecutive cycles without fresh feedback
        self.nmt_state = np.full(n, -1, dtype=np.int16)  # last heartbeat state byte; -1 none yet
        self.emcy_code = np.zeros(n, dtype=np.uint16)  # last EMCY error code (0: none)
        self.emcy_time = np.full(n, np.nan)
        self.emcy_count = np.zeros(n, dtype=np.int64)
        # Frames from the drive's node rejected as implausible (impossible statusword, position jump).
        self.rejected = np.zeros(n, dtype=np.int64)
        self.imu_emcy_code = 0  # last EMCY error code of the IMU node (0: none)
        self.imu_emcy_count = 0
        self.imu_emcy_time = float("nan")
        self.imu_pitch = 0.0
        self.imu_rate = 0.0
        self.imu_fresh = False
        self.imu_stamp = float("nan")
        self.cycle = 0  # number of completed collect() calls

    @property
    def all_fresh(self) -> bool:
        return bool(self.fresh.all())
