"""The host side of the vcan group on a kernel without CAN: one test that boots the VM once.

Collected only when the session's vcan mode is `vm` (see conftest.py); it receives the node ids of the
vcan tests this session selected and runs exactly those inside the guest, on the guest kernel's real
SocketCAN. It passes only when every forwarded test passed there: a failure, an error, a skip or a
missing test inside the guest fails it, with the guest's pytest output in the message.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

pytestmark = pytest.mark.vcan


def test_vcan_group_in_vm(
    request: pytest.FixtureRequest, tmp_path, vm_forwarded_nodeids, vm_harness_path, record_vm_timing
) -> None:
    nodeids = vm_forwarded_nodeids
    assert nodeids, "no vcan tests were selected to run in the VM"
    timing_path = tmp_path / "timing.json"
    cmd = [
        sys.executable,
        str(vm_harness_path),
        "run",
        "--cwd",
        str(request.config.rootpath),
        "--out",
        str(tmp_path / "guest"),
        "--timing",
        str(timing_path),
        "--",
        "-m",
        "vcan",
        "-v",
        "--durations=10",
        *nodeids,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    report = f"{proc.stdout}\n{proc.stderr}"
    print(report)
    if timing_path.exists():
        record_vm_timing(json.loads(timing_path.read_text()))
    assert proc.returncode == 0, f"vcan group failed inside the VM (exit {proc.returncode}):\n{report}"
    summary = re.findall(r"=+ (.*\d+ passed.*) in [\d.]+s", proc.stdout)
    assert summary, f"no pytest summary from the guest:\n{report}"
    passed = int(re.search(r"(\d+) passed", summary[-1]).group(1))
    others = re.findall(r"(\d+) (failed|skipped|xfailed|xpassed|error|errors|deselected)", summary[-1])
    assert passed == len(nodeids) and not others, (
        f"the guest ran {summary[-1]!r} for {len(nodeids)} forwarded tests:\n{report}"
    )
