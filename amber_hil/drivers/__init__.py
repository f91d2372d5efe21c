"""CAN driver layer: bus opening, the CiA 402 and MIT codecs, the actuator bus, the drives' SDO set-up,
bus budget, DBC, logs.

Imports nothing of amber_hil / controller / sim_plant. The simulated plant imports the same codecs,
so both sides of the wire are one piece of code.

PDO mapping (CANopen little-endian; n = node id 1..127)
=======================================================

The codecs implement this mapping; at start, in pre-operational, the master writes it to every
CiA 402 drive over SDO and reads it back (communication parameters 0x1400/0x1401, 0x1800/0x1801:
COB-ID, transmission type 1 = every SYNC; mapping 0x1600/0x1601, 0x1A00/0x1A01), together with the
mode of operation, the position-loop gains, max torque, heartbeat and RPDO deadline
(`drive_setup`, `drive_objects`, the drive's EDS in `eds/`; docs/drives.md). A PDO not used on a
channel is disabled (COB-ID bit 31). A drive that does not hold the mapping refuses the start.

CAN FD channel (fd = true): one 12-byte PDO each way per drive, FD frames with BRS when
dbitrate > bitrate.

=========  ===========  ======  ======================================================  =============
frame      COB-ID       bytes   layout (byte offset: object)                            units
=========  ===========  ======  ======================================================  =============
SYNC       0x080        0       —  (master; starts each cycle)
TPDO1      0x180 + n    12      0: statusword 0x6041 u16, 2: position actual 0x6064     counts,
                                i32, 6: velocity actual 0x606C i32, 10: torque actual   counts/s,
                                0x6077 i16                                              ‰ rated
RPDO1      0x200 + n    12      0: controlword 0x6040 u16, 2: target position 0x607A    counts,
                                i32, 6: velocity offset 0x60B1 i32, 10: torque offset   counts/s,
                                0x60B2 i16                                              ‰ rated
=========  ===========  ======  ======================================================  =============

Classic CAN channel (fd = false): the same objects over two 6-byte PDOs each way (DLC 6, not padded
to 8, which would cost 16 stuffed bits per frame):

=========  ===========  ======  ======================================================
TPDO1      0x180 + n    6       0: statusword u16, 2: position actual i32
TPDO2      0x280 + n    6       0: velocity actual i32, 4: torque actual i16
RPDO1      0x200 + n    6       0: controlword u16, 2: target position i32
RPDO2      0x300 + n    6       0: velocity offset i32, 4: torque offset i16
=========  ===========  ======  ======================================================

Every channel:

=========  ===========  ======  ======================================================
NMT        0x000        2       0: command (01 start, 02 stop, 80 pre-op, 81 reset node,
                                82 reset comm), 1: node (0 = all)
EMCY       0x080 + n    8       0: error code 0x603F u16, 2: error register 0x1001 u8,
                                3..7: vendor bytes
Heartbeat  0x700 + n    1       0: NMT state (00 boot-up, 04 stopped, 05 operational,
                                7F pre-operational)
IMU        0x180 + m    8       0: torso pitch i32 µrad, 4: pitch rate i32 µrad/s
                                (m = [imu] node_id; sent after every SYNC)
=========  ===========  ======  ======================================================

On an FD channel every frame the stack sends is an FD frame (BRS as above), except MIT frames.

MIT actuators (protocol = "mit"; classic frames on any channel): command on COB-ID = node id, 8 bytes;
reply on COB-ID = reply_id (the firmware's master id, default 0x000), 6 bytes, byte 0 = motor id;
big-endian bit fields per `drivers.mit`. The motor answers every frame; no SYNC.

Units (one place per codec): `cia402.Cia402Scaling` — joint rad = direction·counts/counts_per_rad +
offset_rad; rad/s = direction·(counts/s)/counts_per_rad; N·m = direction·‰·rated_torque_nm/1000.
`mit.MitScaling` — joint = direction·motor (+ offset_rad for position), per-motor ranges `MitRanges`.

Cycle: SYNC → every drive's TPDO(s) (+ IMU) → master's RPDO(s) / MIT commands (→ MIT replies, collected
in the next cycle). Statusword/controlword state machine: `cia402.TRANSITIONS`.
"""
