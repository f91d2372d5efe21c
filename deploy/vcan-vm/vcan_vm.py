#!/usr/bin/env python3
"""Real SocketCAN for the vcan test group, on any Linux machine.

A robot PC or a normal laptop has vcan (`modprobe vcan`): the group runs there directly. The
development and CI machines run a kernel without CAN (socket.AF_CAN fails with errno 97), so this
script boots a small VM whose kernel has it and runs the group inside:

- kernel: Debian's PREEMPT_RT kernel (the meta package linux-image-rt-amd64, resolved at install time
  to the current linux-image-<abi>-rt-amd64), fetched with `apt-get download` and unpacked with
  `dpkg -x` into a cache folder. It is the kernel flavour a robot PC runs, so the guest is PREEMPT_RT.
- runner: virtme-ng (`vng`, PyPI) with Debian's qemu-system-x86 boots that kernel on a read-only
  snapshot of this machine's root file system, so the project's venv is visible inside unchanged.
  TCG (`--disable-kvm`): the /dev/kvm of these machines is a nested PVM that cannot boot a stock kernel.
- I/O: the guest's console output is not returned reliably, so the guest writes its pytest output,
  timings and exit status into a `--rwdir` folder that the host reads afterwards.

Sub-commands (exit status in brackets):
  probe      does this host have vcan? [0 yes, 1 no]
  install    install what the VM needs, idempotently; prints the kernel it will boot [0, 2 on error]
  run -- ARGS  boot the VM, bring up vcan0 and vcan1 (CAN FD MTU 72), run `python -m pytest ARGS`
             inside, print its output [the guest pytest's exit status; 90 the guest could not set up
             vcan; 91 the VM gave no result (crash or timeout); 2 host-side set-up error]
  exec -- CMD  the same VM and links, but run CMD (the venv's bin first on PATH) instead of pytest
             [CMD's exit status]. The guest's root is read-only: CMD writes into --out. The 1 kHz
             budget's guest stage wants links named as the robot file's channels:
             `exec --out /tmp/b -- sh -c 'bash deploy/can-setup.sh --vcan can0 can1 &&
             amber-hil bench budget --budget-out /tmp/b/budget.json'` (deploy/README.md)

Environment: AMBER_HIL_VCAN_VM_CACHE (kernel cache, default ~/.cache/amber-hil/vcan-vm),
AMBER_HIL_VENV (the venv whose python runs the guest tests, default: the running venv or <repo>/.venv),
AMBER_HIL_VCAN_VM_KERNEL_PKG (meta package, default linux-image-rt-amd64).
The guest sees AMBER_HIL_VCAN_GUEST=1, which tells tests/vcan/conftest.py to use the real links.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
GUEST_ENV = "AMBER_HIL_VCAN_GUEST"
VCAN_LINKS = ("vcan0", "vcan1")
CANFD_MTU = 72
ARPHRD_CAN = 280
IFF_UP = 0x1

# What vng needs on the host besides itself: QEMU, depmod/modprobe (kmod), a static busybox for the
# initramfs, `ip` for the guest's links, `file` to read the kernel version from the image.
APT_PACKAGES = ("qemu-system-x86", "kmod", "busybox-static", "iproute2", "file")
VNG_REQUIREMENT = "virtme-ng>=1.42,<1.43"
KERNEL_META_PACKAGE = os.environ.get("AMBER_HIL_VCAN_VM_KERNEL_PKG", "linux-image-rt-amd64")
# Host environment forwarded into the guest (virtme starts it with a bare environment). OpenBLAS
# variables matter: some processors need them or numpy's OpenBLAS computes wrong results.
FORWARDED_ENV = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "RERUN_ANALYTICS", "CI", "PYTHONHASHSEED")

EXIT_GUEST_SETUP = 90
EXIT_NO_RESULT = 91
EXIT_HOST_SETUP = 2


class SetupError(RuntimeError):
    """Something the host needs is missing or failed to install; the message says what to do."""


@dataclass(frozen=True)
class Kernel:
    package: str
    version: str
    release: str  # `uname -r` inside the guest
    vmlinuz: Path


def cache_dir() -> Path:
    env = os.environ.get("AMBER_HIL_VCAN_VM_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "amber-hil" / "vcan-vm"


def venv_dir() -> Path:
    env = os.environ.get("AMBER_HIL_VENV")
    if env:
        return Path(env)
    if sys.prefix != sys.base_prefix:
        return Path(sys.prefix)
    return REPO / ".venv"


# --- does the host have vcan? ---------------------------------------------------------------------


def host_has_vcan() -> tuple[bool, str]:
    """(True, how) when this kernel speaks CAN_RAW and has (or can load) vcan; else (False, why)."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN (not Linux)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return False, f"the kernel has no CAN_RAW sockets ({exc.strerror})"
        raise
    sock.close()
    if Path("/sys/module/vcan").exists():
        return True, "vcan module loaded"
    release = os.uname().release
    if any(Path(f"/lib/modules/{release}").rglob("vcan.ko*")):
        return True, "vcan module available"
    return False, f"CAN_RAW works but no vcan module for kernel {release}"


def vcan_link_problems(names: tuple[str, ...] = VCAN_LINKS, mtu: int = CANFD_MTU) -> list[str]:
    """Why the links `names` are not usable as CAN FD vcan links (empty when they all are)."""
    problems = []
    for name in names:
        sysfs = Path("/sys/class/net") / name
        if not sysfs.exists():
            problems.append(f"{name}: no such link")
            continue
        if int((sysfs / "type").read_text()) != ARPHRD_CAN:
            problems.append(f"{name}: not a CAN link")
        if int((sysfs / "mtu").read_text()) != mtu:
            problems.append(f"{name}: mtu {int((sysfs / 'mtu').read_text())}, want {mtu} (CAN FD)")
        if not int((sysfs / "flags").read_text(), 16) & IFF_UP:
            problems.append(f"{name}: down")
    return problems


# --- install --------------------------------------------------------------------------------------


def _run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, check=False, text=True, capture_output=True, **kwargs)


def _is_root() -> bool:
    return os.geteuid() == 0


def missing_apt_packages() -> list[str]:
    missing = []
    for pkg in APT_PACKAGES:
        res = _run(["dpkg-query", "-W", "-f=${Status}", pkg])
        if res.returncode != 0 or "install ok installed" not in res.stdout:
            missing.append(pkg)
    return missing


def _apt_get(args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    return _run(["apt-get", "-q", *args], env=env)


def install_apt_packages() -> None:
    missing = missing_apt_packages()
    if not missing:
        return
    command = ["apt-get", "install", "-y", "--no-install-recommends", *missing]
    if not _is_root():
        raise SetupError(f"Debian packages missing: {' '.join(missing)}; run as root: {' '.join(command)}")
    print(f"vcan-vm: installing {' '.join(missing)}", file=sys.stderr)
    res = _apt_get(command[1:])
    if res.returncode != 0:
        _apt_get(["update"])
        res = _apt_get(command[1:])
    if res.returncode != 0:
        raise SetupError(f"`{' '.join(command)}` failed:\n{res.stdout[-2000:]}{res.stderr[-2000:]}")


def vng_path() -> Path:
    return venv_dir() / "bin" / "vng"


def install_vng() -> None:
    if vng_path().exists():
        return
    python = venv_dir() / "bin" / "python"
    if not python.exists():
        raise SetupError(f"no venv python at {python}: create the project venv first (make test) or set AMBER_HIL_VENV")
    print(f"vcan-vm: pip installing {VNG_REQUIREMENT} into {venv_dir()}", file=sys.stderr)
    res = _run([str(python), "-m", "pip", "install", "-q", VNG_REQUIREMENT])
    if res.returncode != 0 or not vng_path().exists():
        raise SetupError(f"pip install {VNG_REQUIREMENT} failed:\n{res.stdout[-2000:]}{res.stderr[-2000:]}")


def _resolve_kernel_package() -> tuple[str, str]:
    """(linux-image-<abi>-rt-amd64, version) that the meta package currently depends on."""
    for attempt in range(2):
        res = _run(["apt-cache", "depends", "--no-recommends", "--no-suggests", KERNEL_META_PACKAGE])
        match = re.search(r"Depends:\s*(linux-image-\S+)", res.stdout)
        if match:
            package = match.group(1)
            show = _run(["apt-cache", "show", "--no-all-versions", package])
            version = re.search(r"^Version:\s*(\S+)", show.stdout, re.MULTILINE)
            if version:
                return package, version.group(1)
        if attempt == 0:
            if not _is_root():
                break
            _apt_get(["update"])
    raise SetupError(
        f"cannot resolve the kernel of {KERNEL_META_PACKAGE} with apt-cache; run `apt-get update` as root, "
        "or set AMBER_HIL_VCAN_VM_KERNEL_PKG to a Debian kernel meta package"
    )


def _cached_kernels() -> list[Kernel]:
    kernels = []
    for marker in cache_dir().glob("*/kernel.json"):
        meta = json.loads(marker.read_text())
        vmlinuz = marker.parent / meta["vmlinuz"]
        if vmlinuz.exists():
            kernels.append(Kernel(meta["package"], meta["version"], meta["release"], vmlinuz))
    return sorted(kernels, key=lambda k: k.vmlinuz.stat().st_mtime)


def _check_kernel_config(root: Path, release: str) -> None:
    config = (root / "boot" / f"config-{release}").read_text()
    for option in ("CONFIG_CAN_VCAN", "CONFIG_CAN_RAW", "CONFIG_PREEMPT_RT"):
        if not re.search(rf"^{option}=[ym]$", config, re.MULTILINE):
            raise SetupError(f"kernel {release} lacks {option}: choose another AMBER_HIL_VCAN_VM_KERNEL_PKG")


def ensure_kernel(refresh: bool = False) -> Kernel:
    """The cached kernel (newest), or fetch the one the meta package names now."""
    cached = _cached_kernels()
    if cached and not refresh:
        return cached[-1]
    package, version = _resolve_kernel_package()
    dest = cache_dir() / f"{package}_{version}"
    for kernel in cached:
        if kernel.vmlinuz.is_relative_to(dest):
            return kernel
    cache_dir().mkdir(parents=True, exist_ok=True)
    print(f"vcan-vm: fetching {package} {version} into {dest}", file=sys.stderr)
    work = Path(tempfile.mkdtemp(dir=cache_dir(), prefix=".fetch-"))
    try:
        res = _run(["apt-get", "download", f"{package}={version}"], cwd=work)
        debs = list(work.glob("*.deb"))
        if res.returncode != 0 or len(debs) != 1:
            raise SetupError(f"apt-get download {package}={version} failed:\n{res.stderr[-2000:]}")
        root = work / "root"
        res = _run(["dpkg", "-x", str(debs[0]), str(root)])
        if res.returncode != 0:
            raise SetupError(f"dpkg -x {debs[0].name} failed:\n{res.stderr[-2000:]}")
        debs[0].unlink()
        images = sorted((root / "boot").glob("vmlinuz-*"))
        if len(images) != 1:
            raise SetupError(f"{package}: expected one boot/vmlinuz-*, found {[p.name for p in images]}")
        release = images[0].name.removeprefix("vmlinuz-")
        _check_kernel_config(root, release)
        # vng reads modules.dep to put virtio/9p modules in its initramfs; the .deb ships none.
        res = _run(["depmod", "-a", "-b", str(root), release])
        if res.returncode != 0:
            raise SetupError(f"depmod for {release} failed:\n{res.stderr[-2000:]}")
        meta = {"package": package, "version": version, "release": release, "vmlinuz": f"root/boot/{images[0].name}"}
        (work / "kernel.json").write_text(json.dumps(meta, indent=1))
        shutil.rmtree(dest, ignore_errors=True)
        work.rename(dest)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return Kernel(package, version, release, dest / meta["vmlinuz"])


def install(refresh_kernel: bool = False) -> Kernel:
    install_apt_packages()
    install_vng()
    return ensure_kernel(refresh=refresh_kernel)


# --- run ------------------------------------------------------------------------------------------


def guest_script(out: Path, cwd: Path, python: Path, command: list[str]) -> str:
    """POSIX sh run as root inside the VM; everything it learns goes into files under `out`.
    `command` runs with the venv's bin first on PATH; its output goes to `pytest.log`."""
    q = shlex.quote
    env = [f"{GUEST_ENV}=1", "PYTHONDONTWRITEBYTECODE=1", "PYTHONUNBUFFERED=1"]
    env += [f"{name}={q(os.environ[name])}" for name in FORWARDED_ENV if name in os.environ]
    links = " ".join(VCAN_LINKS)
    return f"""#!/bin/sh
# Written by deploy/vcan-vm/vcan_vm.py; runs as root inside the VM.
OUT={q(str(out))}
exec >"$OUT/guest.log" 2>&1
finish() {{ echo "$1" >"$OUT/status.tmp"; mv "$OUT/status.tmp" "$OUT/status"; exit 0; }}
read -r boot _ </proc/uptime
echo "$boot" >"$OUT/boot_s"
uname -a
cat /sys/kernel/realtime 2>/dev/null | sed 's/^/realtime: /'
modprobe vcan || finish {EXIT_GUEST_SETUP}
for link in {links}; do
    ip link add dev "$link" type vcan || finish {EXIT_GUEST_SETUP}
    ip link set "$link" mtu {CANFD_MTU} || finish {EXIT_GUEST_SETUP}
    ip link set up "$link" || finish {EXIT_GUEST_SETUP}
done
ip -details link show type vcan
export {" ".join(env)}
export PATH={q(str(python.parent))}:"$PATH"
cd {q(str(cwd))} || finish {EXIT_GUEST_SETUP}
read -r t0 _ </proc/uptime
{" ".join(q(a) for a in command)} >"$OUT/pytest.log" 2>&1
rc=$?
read -r t1 _ </proc/uptime
echo "$t0 $t1" >"$OUT/pytest_window"
finish "$rc"
"""


def _tail(path: Path, chars: int = 4000) -> str:
    return path.read_text(errors="replace")[-chars:] if path.exists() else f"({path.name} missing)"


def run(
    pytest_args: list[str],
    cwd: Path = REPO,
    command: list[str] | None = None,
    out: Path | None = None,
    timeout_s: float = 1500.0,
    memory: str = "2G",
    cpus: int = 2,
    timing_path: Path | None = None,
) -> int:
    kernel = install()
    python = venv_dir() / "bin" / "python"
    out = Path(out) if out else Path(tempfile.mkdtemp(prefix="amber-hil-vcan-vm-"))
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("status", "boot_s", "pytest_window", "pytest.log", "guest.log"):
        (out / stale).unlink(missing_ok=True)
    script = out / "guest.sh"
    if command is None:
        command = [str(python), "-m", "pytest", "-p", "no:cacheprovider", *pytest_args]
    script.write_text(guest_script(out, cwd, python, command))
    cmd = [
        str(vng_path()),
        "--run",
        str(kernel.vmlinuz),
        "--disable-kvm",
        "--force-9p",
        "--memory",
        memory,
        "--cpus",
        str(cpus),
        "--rwdir",
        str(out),
        "--cwd",
        str(cwd),
        "--exec",
        f"sh {shlex.quote(str(script))}",
    ]
    env = {**os.environ, "PATH": f"{vng_path().parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    print(f"vcan-vm: booting {kernel.release} (TCG) to run {' '.join(command)}", file=sys.stderr)
    start = time.monotonic()
    with open(out / "vng.log", "w") as vng_log:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=vng_log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=cwd,
            start_new_session=True,
        )
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            # QEMU is vng's child: end the whole session this script started, and only that.
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    wall_s = time.monotonic() - start

    timing = {"kernel": kernel.release, "vm_wall_s": round(wall_s, 2)}
    if (out / "boot_s").exists():
        timing["boot_s"] = float((out / "boot_s").read_text())
    if (out / "pytest_window").exists():
        t0, t1 = map(float, (out / "pytest_window").read_text().split())
        timing["pytest_s"] = round(t1 - t0, 2)
    (out / "timing.json").write_text(json.dumps(timing, indent=1))
    if timing_path:
        Path(timing_path).write_text(json.dumps(timing, indent=1))

    if (out / "pytest.log").exists():
        sys.stdout.write((out / "pytest.log").read_text(errors="replace"))
    print(f"vcan-vm: {json.dumps(timing)} (guest files in {out})")
    if not (out / "status").exists():
        why = f"timed out after {timeout_s:.0f} s" if wall_s >= timeout_s else f"vng exited {proc.returncode}"
        print(
            f"vcan-vm: the VM gave no result ({why})\n"
            f"--- guest.log ---\n{_tail(out / 'guest.log')}\n--- vng.log ---\n{_tail(out / 'vng.log')}"
        )
        return EXIT_NO_RESULT
    status = int((out / "status").read_text())
    if status == EXIT_GUEST_SETUP:
        print(f"vcan-vm: the guest could not set up vcan:\n{_tail(out / 'guest.log')}")
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("probe", help="does this host have vcan? exit 0 yes, 1 no")
    p_install = sub.add_parser("install", help="install the VM's needs (idempotent)")
    p_install.add_argument(
        "--refresh-kernel",
        action="store_true",
        help="fetch the kernel the meta package names now, even if one is cached",
    )
    p_run = sub.add_parser("run", help="boot the VM and run `pytest ARGS` inside")
    p_exec = sub.add_parser("exec", help="boot the VM and run COMMAND inside (vcan0/vcan1 up; it writes into --out)")
    for p in (p_run, p_exec):
        p.add_argument("--cwd", type=Path, default=REPO, help="guest working directory (default: the repo)")
        p.add_argument("--out", type=Path, help="folder shared with the guest (default: a new temp folder)")
        p.add_argument("--timeout", type=float, default=1500.0, help="seconds before the VM is ended")
        p.add_argument("--memory", default="2G")
        p.add_argument("--cpus", type=int, default=2)
        p.add_argument("--timing", type=Path, help="also write the timing JSON here")
    p_run.add_argument("pytest_args", nargs=argparse.REMAINDER, help="after --: arguments for pytest")
    p_exec.add_argument("guest_command", nargs=argparse.REMAINDER, help="after --: the command and its arguments")
    args = parser.parse_args(argv)

    if args.command == "probe":
        ok, how = host_has_vcan()
        print(f"host vcan: {'yes' if ok else 'no'} ({how})")
        return 0 if ok else 1
    try:
        if args.command == "install":
            kernel = install(refresh_kernel=args.refresh_kernel)
            print(f"vcan-vm: ready: {kernel.package} {kernel.version} ({kernel.release}) at {kernel.vmlinuz}")
            return 0
        if args.command == "exec":
            command = args.guest_command[1:] if args.guest_command[:1] == ["--"] else args.guest_command
            if not command:
                parser.error("exec: give the command after --")
            pytest_args = []
        else:
            pytest_args = args.pytest_args[1:] if args.pytest_args[:1] == ["--"] else args.pytest_args
            command = None
        return run(
            pytest_args,
            command=command,
            cwd=args.cwd.resolve(),
            out=args.out,
            timeout_s=args.timeout,
            memory=args.memory,
            cpus=args.cpus,
            timing_path=args.timing,
        )
    except SetupError as exc:
        print(f"vcan-vm: {exc}", file=sys.stderr)
        return EXIT_HOST_SETUP


if __name__ == "__main__":
    sys.exit(main())
