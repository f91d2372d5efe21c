"""The typed schema of the robot file and the plant file: pydantic models, one module per owner of its tables.

A leaf like `amber_hil.robot`: it imports nothing else of the project, so every layer may read its own
section's type from here. Files are read and merged by `amber_hil.config`; after loading, code reads
these frozen models, never the raw TOML dict. robot.py: [robot] [limits] [initial_pose]; can.py:
[can] [[can.channels]] [imu] [[drives]]; controller.py: [controller] [clf] [gait] [mpc] [setpoints]
[smoothing]; loop.py: [loop]; ops.py: [ops] (and the operator file's [operator]); robot_file.py: the
whole file and the rules across tables (docs/config.md describes every table). plant.py: the plant
file, the simulated robot as built (read by sim_plant.profile; docs/plant.md).
"""

from amber_hil.schema.robot_file import RobotFile

__all__ = ["RobotFile"]
