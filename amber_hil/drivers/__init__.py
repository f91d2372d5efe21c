"""CAN driver layer: bus opening, the CiA 402 and MIT codecs, the actuator bus, the drives' SDO set-up,
bus budget, DBC, logs.

Imports nothing of amber_hil / controller / sim_plant. The simulated plant imports the same codecs,
so both sides of the wire are one piece of code.

The codecs implement the PDO mapping of docs/drives.md, "PDO mapping" (FD: one 12-byte PDO each way
per drive; classic: two 6-byte PDOs each way; the IMU frame; MIT frames). At start the master writes
that mapping to every CiA 402 drive over SDO and reads it back (`drive_setup`); a drive that does not
hold it refuses the start. Units: `cia402.Cia402Scaling`, `mit.MitScaling`. Cycle: SYNC → TPDO(s)
(+ IMU) → RPDO(s) / MIT commands; state machine `cia402.TRANSITIONS`.
"""
