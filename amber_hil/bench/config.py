"""The robot file's load cost: building the schema's models, validating a whole file, and the loader.

Build: CPU time to import `amber_hil.schema` (class creation and pydantic's validator build) in fresh
processes, pydantic itself already imported. Validate: CPU time of one `RobotFile.model_validate` of
the packaged amber3.toml with deploy/robot.toml merged over it. Load: `load_app_config` of that file
(TOML, validation, URDF, CAN layout). docs/config.md compares these with msgspec.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from amber_hil.bench import main, percentiles_us

NAME = "config"
DESCRIPTION = "robot file: schema build, whole-file validation and load times (CPU)"
DEPLOY_ROBOT_FILE = Path(__file__).resolve().parents[2] / "deploy" / "robot.toml"
_BUILD = (
    "import time, pydantic\nt = time.process_time()\nimport amber_hil.schema.robot_file\nprint(time.process_time() - t)"
)


def _cpu(f, n: int) -> list[float]:
    f()
    samples = []
    for _ in range(n):
        t = time.process_time_ns()
        f()
        samples.append((time.process_time_ns() - t) * 1e-9)
    return samples


def run(args) -> dict:
    from amber_hil.config import load_app_config, read_robot_document
    from amber_hil.schema import RobotFile

    quick = getattr(args, "quick", False)
    builds = [
        float(
            subprocess.run([sys.executable, "-c", _BUILD], capture_output=True, text=True, check=True).stdout.split()[
                -1
            ]
        )
        for _ in range(3 if quick else 15)
    ]
    path = DEPLOY_ROBOT_FILE if DEPLOY_ROBOT_FILE.exists() else None
    doc = read_robot_document(path).doc
    result = {
        "schema_build_ms_median": sorted(builds)[len(builds) // 2] * 1e3,
        "schema_build_ms_max": max(builds) * 1e3,
    }
    result.update(percentiles_us(_cpu(lambda: RobotFile.model_validate(doc), 200 if quick else 2000), "validate"))
    result.update(percentiles_us(_cpu(lambda: load_app_config(path), 5 if quick else 30), "load_app_config"))
    return result


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
