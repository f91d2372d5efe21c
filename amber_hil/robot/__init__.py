"""AMBER 3 description shared by controller and plant (a leaf: imports nothing of the project)."""

from amber_hil.robot.description import (
    ANKLE_HEIGHT_M,
    SIDES,
    SOLE_HEEL_M,
    SOLE_TOE_M,
    ConfigError,
    JointLimits,
    RobotDescription,
    load_robot,
    read_robot_file,
)
from amber_hil.robot.model_terms import (
    ModelTerms,
    compute_terms,
    constrained_dynamics,
    contact_jacobian,
    impact_map,
)

__all__ = [
    "ANKLE_HEIGHT_M", "SIDES", "SOLE_HEEL_M", "SOLE_TOE_M", "ConfigError", "JointLimits",
    "RobotDescription", "load_robot", "read_robot_file", "ModelTerms", "compute_terms",
    "constrained_dynamics", "contact_jacobian", "impact_map",
]
