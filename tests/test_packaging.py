"""The installed distribution: one import namespace, and the Python floor it declares."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_installs_only_the_amber_hil_namespace(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = tmp_path.glob("amber_hil-*.whl")
    tops = {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"amber_hil"}
    names = zipfile.ZipFile(wheel).namelist()
    for sub in ("controller", "drivers", "sim_plant", "robot"):
        assert f"amber_hil/{sub}/__init__.py" in names
    assert "amber_hil/robot/amber3.urdf" in names
    assert "amber_hil/drivers/eds/amber_cia402_drive.eds" in names  # the drive the master configures


def test_requires_python_floor_is_what_the_code_needs() -> None:
    spec = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    assert spec.startswith(">=3.11"), spec  # tomllib (3.11) is used by the config loader
    assert sys.version_info >= (3, 11)


def _python_310() -> str | None:
    """A Python 3.10 interpreter if the machine has one (PATH, or pyenv's versions folder)."""
    found = shutil.which("python3.10")
    if found and subprocess.run([found, "-c", "pass"], capture_output=True).returncode == 0:
        return found
    pyenv = sorted(Path("/root/.pyenv/versions").glob("3.10.*/bin/python3.10"))
    return str(pyenv[-1]) if pyenv else None


@pytest.mark.skipif(_python_310() is None, reason="no Python 3.10 on this machine to try the floor with")
def test_pip_refuses_to_install_below_the_floor(tmp_path: Path) -> None:
    done = subprocess.run(
        [_python_310(), "-m", "pip", "install", "--dry-run", "--no-deps", "--target", str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode != 0
    assert "requires a different Python" in done.stdout + done.stderr
