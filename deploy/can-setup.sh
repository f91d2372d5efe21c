#!/usr/bin/env bash
# Bring the robot's CAN (FD) links up with the stack's bit timing. Idempotent: a link that already has
# the wanted settings and is up is left alone (a running controller keeps its bus); one that differs is
# taken down, reconfigured and brought up again. See deploy/README.md.
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: can-setup.sh [options] IFACE...
       can-setup.sh [options] --config ROBOT.toml

Options:
  --bitrate B       nominal (arbitration) bit rate, bit/s         (default 1000000)
  --dbitrate B      CAN FD data-phase bit rate, bit/s             (default 5000000)
  --classic         classic CAN: no FD, no data phase
  --restart-ms N    automatic restart N ms after bus-off          (default 100)
  --txqueuelen N    transmit queue length, frames                 (default 128)
  --vcan            virtual links for bench tests: created with `ip link add type vcan`,
                    MTU 72 (CAN FD) or 16 (--classic); no bit timing
  --config FILE     take the socketcan channels (name, fd, bitrate, dbitrate) from this robot file,
                    merged over the packaged defaults and validated by amber_hil.config.load_robot_file
  --python PY       the python that has amber-hil installed, for --config (default: python3)
  --down            take the links down (vcan links are deleted)
  --force           reconfigure even when a link already matches
  --dry-run         print the commands that would run; change nothing
  -h, --help        this text

Exit status: 0 done (or nothing to do), 1 a link is missing or a command failed, 2 bad usage.
EOF
}

IP=${CAN_SETUP_IP:-ip}                 # overridable so tests can stand in a fake `ip`
MODPROBE=${CAN_SETUP_MODPROBE:-modprobe}

bitrate=1000000
dbitrate=5000000
fd=1
restart_ms=100
# 128 frames is 30+ cycles of this stack's traffic per bus; a longer queue would only turn a bus
# overload into latency that the loop cannot see, a shorter one makes sends fail with ENOBUFS.
txqueuelen=128
vcan=0
down=0
force=0
dry_run=0
config=""
python=python3
ifaces=()

die_usage() { echo "can-setup.sh: $1 (see --help)" >&2; exit 2; }
need_value() { [[ $# -ge 2 && -n $2 ]] || die_usage "$1 needs a value"; }
is_uint() { [[ $1 =~ ^[0-9]+$ ]]; }

while [[ $# -gt 0 ]]; do
    case $1 in
        --bitrate) need_value "$@"; bitrate=$2; shift 2 ;;
        --dbitrate) need_value "$@"; dbitrate=$2; shift 2 ;;
        --classic) fd=0; shift ;;
        --restart-ms) need_value "$@"; restart_ms=$2; shift 2 ;;
        --txqueuelen) need_value "$@"; txqueuelen=$2; shift 2 ;;
        --vcan) vcan=1; shift ;;
        --config) need_value "$@"; config=$2; shift 2 ;;
        --python) need_value "$@"; python=$2; shift 2 ;;
        --down) down=1; shift ;;
        --force) force=1; shift ;;
        --dry-run) dry_run=1; shift ;;
        -h|--help) usage; exit 0 ;;
        -*) die_usage "unknown option $1" ;;
        *) ifaces+=("$1"); shift ;;
    esac
done

for pair in "bitrate:$bitrate" "dbitrate:$dbitrate" "restart-ms:$restart_ms" "txqueuelen:$txqueuelen"; do
    is_uint "${pair#*:}" || die_usage "--${pair%%:*} must be a whole number, got '${pair#*:}'"
done
[[ $bitrate -gt 0 && $bitrate -le 1000000 ]] || die_usage "--bitrate $bitrate: CAN arbitration rates are 1..1000000 bit/s"
[[ $fd -eq 0 || $dbitrate -ge $bitrate ]] || die_usage "--dbitrate $dbitrate is below --bitrate $bitrate"
[[ -z $config || ${#ifaces[@]} -eq 0 ]] || die_usage "give either --config or interface names, not both"

# One line per link: NAME FD(0|1) BITRATE DBITRATE.
links=()
if [[ -n $config ]]; then
    [[ -r $config ]] || die_usage "--config $config: no such readable file"
    if ! channel_lines=$("$python" - "$config" <<'EOF'
import sys

try:
    from amber_hil.config import AppConfigError, load_robot_file
except ImportError as exc:
    sys.exit(f"--config needs the amber-hil package ({exc}); pass --python /opt/amber-hil/venv/bin/python")
try:
    robot_file = load_robot_file(sys.argv[1])
except AppConfigError as exc:
    sys.exit(str(exc))
for ch in robot_file.can.channels:
    if ch.interface == "socketcan":
        print(ch.name, int(ch.fd), ch.bitrate, ch.dbitrate or 0)
EOF
    ); then
        echo "can-setup.sh: could not read the channels of $config" >&2
        exit 1
    fi
    while read -r line; do
        [[ -n $line ]] && links+=("$line")
    done <<<"$channel_lines"
    [[ ${#links[@]} -gt 0 ]] || { echo "can-setup.sh: $config has no socketcan channel" >&2; exit 1; }
else
    [[ ${#ifaces[@]} -gt 0 ]] || die_usage "no interface given"
    for name in "${ifaces[@]}"; do
        links+=("$name $fd $bitrate $dbitrate")
    done
fi
for line in "${links[@]}"; do
    name=${line%% *}
    [[ $name =~ ^[A-Za-z0-9_.-]{1,15}$ ]] || die_usage "'$name' is not a network interface name"
done

run() {
    if [[ $dry_run -eq 1 ]]; then
        echo "+ $*"
        return 0
    fi
    "$@" || {
        echo "can-setup.sh: '$*' failed$([[ $EUID -ne 0 ]] && echo " (it needs root / CAP_NET_ADMIN: run with sudo)")" >&2
        exit 1
    }
}

link_details() { "$IP" -details link show dev "$1" 2>/dev/null; }

# True when `ip -details link show` of a link shows every wanted setting and the link is up.
matches() {
    local details=$1 want_mtu=$2
    shift 2
    local up_flag='<([A-Z_,-]*,)?UP[,>]'
    [[ $details =~ $up_flag ]] || return 1
    [[ $details =~ [[:space:]]mtu[[:space:]]${want_mtu}[[:space:]] ]] || return 1
    [[ $details =~ [[:space:]]qlen[[:space:]]$txqueuelen([[:space:]]|$) ]] || return 1
    local pattern
    for pattern in "$@"; do
        [[ $details =~ $pattern ]] || return 1
    done
}

setup_can() {
    local name=$1 link_fd=$2 link_bitrate=$3 link_dbitrate=$4 details mtu timing
    if ! details=$(link_details "$name"); then
        if [[ $dry_run -eq 1 ]]; then
            echo "# $name: not present here; showing the full set-up"
        else
            echo "can-setup.sh: $name: no such link; is the adapter plugged in and its driver loaded? (ip link; dmesg | grep -i can)" >&2
            return 1
        fi
    fi
    if [[ $link_fd -eq 1 ]]; then
        mtu=72
        timing=(bitrate "$link_bitrate" dbitrate "$link_dbitrate" fd on)
    else
        mtu=16
        timing=(bitrate "$link_bitrate" fd off)
    fi
    local wanted=("[[:space:]]bitrate[[:space:]]${link_bitrate}[[:space:]]" "restart-ms[[:space:]]$restart_ms([[:space:]]|$)")
    if [[ $link_fd -eq 1 ]]; then
        wanted+=("[[:space:]]dbitrate[[:space:]]${link_dbitrate}[[:space:]]")
    fi
    if [[ $force -eq 0 && -n ${details:-} ]] && matches "$details" "$mtu" "${wanted[@]}"; then
        echo "$name: unchanged (up, ${link_bitrate} bit/s$([[ $link_fd -eq 1 ]] && echo ", FD ${link_dbitrate} bit/s"), restart-ms $restart_ms, qlen $txqueuelen)"
        return 0
    fi
    run "$IP" link set dev "$name" down
    run "$IP" link set dev "$name" type can "${timing[@]}" restart-ms "$restart_ms"
    run "$IP" link set dev "$name" txqueuelen "$txqueuelen"
    run "$IP" link set dev "$name" up
    [[ $dry_run -eq 1 ]] || echo "$name: up, ${link_bitrate} bit/s$([[ $link_fd -eq 1 ]] && echo ", FD ${link_dbitrate} bit/s"), restart-ms $restart_ms, qlen $txqueuelen"
}

setup_vcan() {
    local name=$1 link_fd=$2 details mtu
    mtu=$([[ $link_fd -eq 1 ]] && echo 72 || echo 16)
    if details=$(link_details "$name"); then
        if [[ $force -eq 0 ]] && matches "$details" "$mtu" "link/can"; then
            echo "$name: unchanged (vcan up, mtu $mtu, qlen $txqueuelen)"
            return 0
        fi
        [[ $details =~ [[:space:]]vcan[[:space:]] || $dry_run -eq 1 ]] || {
            echo "can-setup.sh: $name exists and is not a vcan link; not touching it" >&2
            return 1
        }
        run "$IP" link set dev "$name" down
    else
        [[ -d /sys/module/vcan ]] || run "$MODPROBE" vcan
        run "$IP" link add dev "$name" type vcan
    fi
    run "$IP" link set dev "$name" mtu "$mtu"
    run "$IP" link set dev "$name" txqueuelen "$txqueuelen"
    run "$IP" link set dev "$name" up
    [[ $dry_run -eq 1 ]] || echo "$name: vcan up, mtu $mtu, qlen $txqueuelen"
}

take_down() {
    local name=$1
    if ! link_details "$name" >/dev/null; then
        echo "$name: not present"
        return 0
    fi
    if [[ $vcan -eq 1 ]]; then
        run "$IP" link delete dev "$name"
    else
        run "$IP" link set dev "$name" down
    fi
    [[ $dry_run -eq 1 ]] || echo "$name: down"
}

status=0
for line in "${links[@]}"; do
    read -r name link_fd link_bitrate link_dbitrate <<<"$line"
    if [[ $down -eq 1 ]]; then
        take_down "$name" || status=1
    elif [[ $vcan -eq 1 ]]; then
        setup_vcan "$name" "$link_fd" || status=1
    else
        [[ $link_fd -eq 0 || $link_dbitrate -ge $link_bitrate ]] || {
            echo "can-setup.sh: $name: dbitrate $link_dbitrate below bitrate $link_bitrate" >&2
            status=1
            continue
        }
        setup_can "$name" "$link_fd" "$link_bitrate" "$link_dbitrate" || status=1
    fi
done
exit "$status"
