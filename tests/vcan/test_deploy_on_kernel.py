"""deploy/'s scripts on a real kernel: can-setup.sh makes vcan links, rt-check.sh reads the kernel.

Inside the VM this is Debian's PREEMPT_RT kernel, the robot PC's kernel flavour, so rt-check.sh's
PREEMPT_RT verdict is checked against the kernel itself (/sys/kernel/realtime).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.vcan

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
BENCH_LINK = "vcan7"


def sh(*args) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", *map(str, args)], capture_output=True, text=True, check=False)


def sysfs(name: str, attr: str) -> str:
    return (Path("/sys/class/net") / name / attr).read_text().strip()


@pytest.fixture
def bench_link():
    if os.geteuid() != 0:
        pytest.fail("creating vcan links needs root (the VM guest runs as root)", pytrace=False)
    yield BENCH_LINK
    sh(DEPLOY / "can-setup.sh", "--down", "--vcan", BENCH_LINK)


def test_can_setup_creates_an_fd_vcan_link_idempotently_and_deletes_it(vcan_links, bench_link):
    first = sh(DEPLOY / "can-setup.sh", "--vcan", bench_link)
    assert first.returncode == 0, first.stdout + first.stderr
    assert (sysfs(bench_link, "type"), sysfs(bench_link, "mtu"), sysfs(bench_link, "tx_queue_len")) == (
        "280",
        "72",
        "128",
    )
    assert int(sysfs(bench_link, "flags"), 16) & 0x1, "link not up"
    again = sh(DEPLOY / "can-setup.sh", "--vcan", bench_link)
    assert again.returncode == 0 and f"{bench_link}: unchanged" in again.stdout, again.stdout + again.stderr
    classic = sh(DEPLOY / "can-setup.sh", "--vcan", "--classic", bench_link)
    assert classic.returncode == 0, classic.stderr
    assert sysfs(bench_link, "mtu") == "16"
    down = sh(DEPLOY / "can-setup.sh", "--down", "--vcan", bench_link)
    assert down.returncode == 0 and not (Path("/sys/class/net") / bench_link).exists(), down.stdout + down.stderr


def test_rt_check_reads_this_kernel(vcan_links):
    res = sh(DEPLOY / "rt-check.sh", "--iface", vcan_links[0], "--iface", vcan_links[1])
    realtime = Path("/sys/kernel/realtime").exists() and Path("/sys/kernel/realtime").read_text().strip() == "1"
    verdict = next(line for line in res.stdout.splitlines() if "PREEMPT_RT kernel" in line)
    assert verdict.startswith("[PASS]" if realtime else "[FAIL]"), res.stdout
    for link in vcan_links:
        assert f"[PASS] CAN link {link}: up, mtu 72" in res.stdout
        assert f"[INFO] CAN link {link}: virtual (no device, no IRQ)" in res.stdout
    if os.environ.get("AMBER_HIL_VCAN_GUEST") == "1":
        # The guest: PREEMPT_RT kernel, root, both links up: every hard requirement holds.
        assert realtime and res.returncode == 0, res.stdout
    else:
        assert res.returncode == (0 if "[FAIL]" not in res.stdout else 1)
