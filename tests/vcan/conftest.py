"""Where the vcan group runs: on this host's kernel, or inside the VM of deploy/vcan-vm.

Every test marked `vcan` needs real SocketCAN links vcan0 and vcan1 with the CAN FD MTU. Three cases,
chosen once per session (AMBER_HIL_VCAN_MODE=host|vm forces one; default auto):

- guest: we are inside the VM (AMBER_HIL_VCAN_GUEST=1); the VM's script made the links.
- host:  this kernel has vcan (robot PC, laptop); the links are made here if we are root, else the
         session fails with the command that makes them.
- vm:    this kernel has no CAN (the dev and CI machines). The selected vcan tests are taken out of the
         host session and handed, by node id, to the one host-side test `test_vcan_group_in_vm`, which
         boots the VM once and runs them there; any failure inside fails it with the guest's output.
         Nothing is skipped: each test either runs in the guest or on the host.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
HARNESS_PATH = REPO / "deploy" / "vcan-vm" / "vcan_vm.py"
CAN_SETUP = REPO / "deploy" / "can-setup.sh"
RUNNER_NAME = "test_vcan_group_in_vm"
RUNNER_PATH = Path(__file__).with_name("test_vm_runner.py")
VM_NODEIDS = pytest.StashKey[list]()
VM_TIMING = pytest.StashKey[dict]()


def load_harness():
    spec = importlib.util.spec_from_file_location("amber_hil_vcan_vm", HARNESS_PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


harness = load_harness()


def vcan_mode() -> str:
    if os.environ.get(harness.GUEST_ENV) == "1":
        return "guest"
    forced = os.environ.get("AMBER_HIL_VCAN_MODE", "auto")
    if forced not in ("auto", "host", "vm"):
        raise pytest.UsageError(f"AMBER_HIL_VCAN_MODE={forced!r}: allowed values are auto, host, vm")
    if forced != "auto":
        return forced
    return "host" if harness.host_has_vcan()[0] else "vm"


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # trylast: runs after -m/-k deselection, so only the vcan tests this session selected move.
    runners = [item for item in items if getattr(item, "originalname", None) == RUNNER_NAME]
    vcan_tests = [item for item in items if item.get_closest_marker("vcan") and item not in runners]
    if vcan_mode() == "vm":
        moved = vcan_tests
        config.stash[VM_NODEIDS] = [item.nodeid for item in vcan_tests]
        if vcan_tests and not runners:
            # Only some vcan files were named on the command line: collect the runner ourselves.
            # Parented to this directory's collector, so the fixtures of this conftest are visible.
            here = next(
                (
                    node
                    for item in vcan_tests
                    for node in item.listchain()
                    if isinstance(node, pytest.Dir) and node.path == RUNNER_PATH.parent
                ),
                None,
            )
            here = here or pytest.Dir.from_parent(vcan_tests[0].session, path=RUNNER_PATH.parent)
            module = pytest.Module.from_parent(here, path=RUNNER_PATH)
            items.extend(i for i in module.collect() if getattr(i, "originalname", None) == RUNNER_NAME)
    else:
        moved = runners
    if moved:
        config.hook.pytest_deselected(items=moved)
        items[:] = [item for item in items if item not in moved]


def pytest_terminal_summary(terminalreporter, exitstatus, config: pytest.Config) -> None:
    timing = config.stash.get(VM_TIMING, None)
    if timing:
        terminalreporter.write_line(
            f"vcan VM ({timing.get('kernel')}): boot {timing.get('boot_s', '?')} s, guest pytest "
            f"{timing.get('pytest_s', '?')} s, VM wall {timing.get('vm_wall_s')} s"
        )


@pytest.fixture(scope="session")
def vcan_links() -> tuple[str, str]:
    """The names of two up CAN FD vcan links; made here when the host has vcan and we are root."""
    problems = harness.vcan_link_problems()
    if problems and vcan_mode() == "host" and os.geteuid() == 0:
        subprocess.run(["bash", str(CAN_SETUP), "--vcan", *harness.VCAN_LINKS], check=True)
        problems = harness.vcan_link_problems()
    if problems:
        pytest.fail(
            f"vcan links not ready ({'; '.join(problems)}): run `sudo {CAN_SETUP} --vcan vcan0 vcan1`, "
            "or AMBER_HIL_VCAN_MODE=vm to use the VM",
            pytrace=False,
        )
    return harness.VCAN_LINKS


@pytest.fixture
def vm_forwarded_nodeids(request: pytest.FixtureRequest) -> list[str]:
    """The node ids of the vcan tests this session hands to the VM (vm mode only)."""
    return request.config.stash.get(VM_NODEIDS, [])


@pytest.fixture
def vm_harness_path() -> Path:
    return HARNESS_PATH


@pytest.fixture
def record_vm_timing(request: pytest.FixtureRequest):
    def record(timing: dict) -> None:
        request.config.stash[VM_TIMING] = timing

    return record
