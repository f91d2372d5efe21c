"""AMBER 3 description shared by controller and plant (a leaf: imports nothing of the project).

`build_robot` takes plain values; the robot file is read and validated by `amber_hil.config`
(`load_robot()` there gives the packaged robot).
"""

from amber_hil.robot.description import (
    SIDES,
    ConfigError,
    JointLimits,
    RobotDescription,
    SoleGeometry,
    build_robot,
)
from amber_hil.robot.model_terms import (
    ModelTerms,
    ModelTermsPass,
    compute_terms,
    constrained_dynamics,
    contact_jacobian,
    impact_map,
)

__all__ = [
    "SIDES",
    "ConfigError",
    "JointLimits",
    "RobotDescription",
    "SoleGeometry",
    "build_robot",
    "ModelTerms",
    "ModelTermsPass",
    "compute_terms",
    "constrained_dynamics",
    "contact_jacobian",
    "impact_map",
]
