#!/usr/bin/env bash
# Can this machine run the 1 kHz walking loop? Checks the kernel, the process limits the loop needs
# (SCHED_FIFO, mlockall), CPU isolation, frequency scaling and the CAN links' interrupts, and prints
# one line per check: PASS, WARN (advice; the loop runs but jitter will be worse), FAIL (a hard
# requirement), INFO. Exit 1 when any hard requirement fails. See deploy/README.md, "Real-time set-up".
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: rt-check.sh [--iface NAME]... [--rtprio N] [--memlock-mb N] [--cpus LIST] [--unit NAME]

  --iface NAME     a CAN link the loop uses (repeatable; default: can0 can1)
  --rtprio N       SCHED_FIFO priority the loop asks for (default 80)
  --memlock-mb N   locked memory the loop needs when not unlimited (default 1024)
  --cpus LIST      CPUs the loop is pinned to, e.g. 2,3 (checked against the isolated set)
  --unit NAME      systemd unit whose limits count as well (default amber-hil.service)

Exit status: 0 every hard requirement holds, 1 one does not, 2 bad usage.
Hard: a PREEMPT_RT kernel; RLIMIT_RTPRIO >= N and RLIMIT_MEMLOCK enough (or root, or the unit
grants them); each CAN link present.
EOF
}

# Test hooks: a fake /proc + /sys tree, the effective uid, and the systemctl to ask (`false`: none).
ROOT=${RT_CHECK_ROOT:-}
EUID_=${RT_CHECK_EUID:-$EUID}
SYSTEMCTL=${RT_CHECK_SYSTEMCTL:-systemctl}

ifaces=()
rtprio=80
memlock_mb=1024
cpus=""
unit=amber-hil.service

die_usage() { echo "rt-check.sh: $1 (see --help)" >&2; exit 2; }
need_value() { [[ $# -ge 2 && -n $2 ]] || die_usage "$1 needs a value"; }

while [[ $# -gt 0 ]]; do
    case $1 in
        --iface) need_value "$@"; ifaces+=("$2"); shift 2 ;;
        --rtprio) need_value "$@"; rtprio=$2; shift 2 ;;
        --memlock-mb) need_value "$@"; memlock_mb=$2; shift 2 ;;
        --cpus) need_value "$@"; cpus=$2; shift 2 ;;
        --unit) need_value "$@"; unit=$2; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) die_usage "unknown argument $1" ;;
    esac
done
[[ $rtprio =~ ^[0-9]+$ && $rtprio -ge 1 && $rtprio -le 99 ]] || die_usage "--rtprio $rtprio: SCHED_FIFO priorities are 1..99"
[[ $memlock_mb =~ ^[0-9]+$ ]] || die_usage "--memlock-mb $memlock_mb: a whole number of MiB"
[[ -z $cpus || $cpus =~ ^[0-9]+([-,][0-9]+)*$ ]] || die_usage "--cpus $cpus: a CPU list like 2,3 or 2-3"
[[ ${#ifaces[@]} -gt 0 ]] || ifaces=(can0 can1)

n_pass=0 n_warn=0 n_fail=0
pass() { echo "[PASS] $*"; n_pass=$((n_pass + 1)); }
warn() { echo "[WARN] $*"; n_warn=$((n_warn + 1)); }
fail() { echo "[FAIL] $*"; n_fail=$((n_fail + 1)); }
info() { echo "[INFO] $*"; }
read_file() { [[ -r $1 ]] && cat "$1" 2>/dev/null || true; }

# Expand a CPU list ("0-2,5") into one number per line.
expand_cpus() {
    local part
    local -a parts
    IFS=, read -ra parts <<<"$1"
    for part in "${parts[@]}"; do
        if [[ $part == *-* ]]; then
            seq "${part%-*}" "${part#*-}"
        elif [[ -n $part ]]; then
            echo "$part"
        fi
    done
}

# "NAME RTPRIO PID" of the threaded handler of IRQ $1 (PREEMPT_RT runs every handler as a thread).
irq_thread() {
    local comm_file comm stat rest
    local -a field
    for comm_file in "$ROOT"/proc/[0-9]*/comm; do
        comm=$(read_file "$comm_file")
        [[ $comm == "irq/$1-"* ]] || continue
        stat=$(read_file "${comm_file%/comm}/stat")
        rest=${stat##*) }
        read -ra field <<<"$rest"
        # /proc/PID/stat field 40 is rt_priority; `rest` starts at field 3.
        echo "$comm ${field[37]:-?} $(basename "${comm_file%/comm}")"
        return 0
    done
    return 1
}

unit_property() {
    local value
    value=$("$SYSTEMCTL" show -p "$1" --value "$unit" 2>/dev/null) || return 1
    [[ -n $value ]] && echo "$value"
}

# ---------------------------------------------------------------------------------------- kernel
release=$(read_file "$ROOT/proc/sys/kernel/osrelease")
version=$(read_file "$ROOT/proc/sys/kernel/version")
realtime=$(read_file "$ROOT/sys/kernel/realtime")
if [[ $realtime == 1 || $version == *PREEMPT_RT* ]]; then
    pass "PREEMPT_RT kernel: ${release:-?} (${version:-?})"
else
    fail "PREEMPT_RT kernel: ${release:-?} is not real-time (${version:-no version}); install linux-image-rt-amd64 and boot it"
fi

# ------------------------------------------------------------------------------------ limits
limits=$(read_file "$ROOT/proc/self/limits")
# /proc/PID/limits is fixed-width: name in columns 1-26, soft limit in 27-47 (the Units column may be empty).
limit_soft() { awk -v name="$1" 'index($0, name) == 1 { v = substr($0, 27, 21); gsub(/ /, "", v); print v }' <<<"$limits"; }
rt_soft=$(limit_soft "Max realtime priority")
ml_soft=$(limit_soft "Max locked memory")

if [[ $EUID_ -eq 0 ]]; then
    pass "RLIMIT_RTPRIO: running as root (CAP_SYS_NICE): SCHED_FIFO $rtprio allowed"
elif [[ $rt_soft == unlimited || ( $rt_soft =~ ^[0-9]+$ && $rt_soft -ge $rtprio ) ]]; then
    pass "RLIMIT_RTPRIO: $rt_soft >= $rtprio"
elif unit_rt=$(unit_property LimitRTPRIO) && [[ $unit_rt == infinity || ( $unit_rt =~ ^[0-9]+$ && $unit_rt -ge $rtprio ) ]]; then
    pass "RLIMIT_RTPRIO: $unit grants LimitRTPRIO=$unit_rt (this shell has ${rt_soft:-?})"
else
    fail "RLIMIT_RTPRIO: ${rt_soft:-?} < $rtprio: SCHED_FIFO refused; set LimitRTPRIO=$rtprio in the unit or 'rtprio $rtprio' in /etc/security/limits.d/"
fi

memlock_bytes=$((memlock_mb * 1024 * 1024))
if [[ $EUID_ -eq 0 ]]; then
    pass "RLIMIT_MEMLOCK: running as root (CAP_IPC_LOCK): mlockall allowed"
elif [[ $ml_soft == unlimited || ( $ml_soft =~ ^[0-9]+$ && $ml_soft -ge $memlock_bytes ) ]]; then
    pass "RLIMIT_MEMLOCK: $ml_soft"
elif unit_ml=$(unit_property LimitMEMLOCK) && [[ $unit_ml == infinity || ( $unit_ml =~ ^[0-9]+$ && $unit_ml -ge $memlock_bytes ) ]]; then
    pass "RLIMIT_MEMLOCK: $unit grants LimitMEMLOCK=$unit_ml (this shell has ${ml_soft:-?})"
else
    fail "RLIMIT_MEMLOCK: ${ml_soft:-?} bytes < ${memlock_mb} MiB: mlockall fails and page faults reach the loop; set LimitMEMLOCK=infinity"
fi

rt_runtime=$(read_file "$ROOT/proc/sys/kernel/sched_rt_runtime_us")
if [[ $rt_runtime == -1 ]]; then
    warn "RT throttling off (sched_rt_runtime_us = -1): a runaway SCHED_FIFO loop can starve the machine; the default 950000 is safer"
elif [[ -n $rt_runtime ]]; then
    info "RT throttling: SCHED_FIFO tasks get at most ${rt_runtime} us of each second (keeps a runaway loop from locking the PC)"
fi

# ---------------------------------------------------------------------------------- CPU set-up
cmdline=$(read_file "$ROOT/proc/cmdline")
isolated=$(read_file "$ROOT/sys/devices/system/cpu/isolated")
if [[ -n $isolated ]]; then
    pass "isolated CPUs: $isolated"
else
    warn "no isolated CPUs: add isolcpus=2,3 nohz_full=2,3 rcu_nocbs=2,3 (your loop CPUs) to the kernel command line, and CPUAffinity= in the unit"
fi
for param in "nohz_full:the scheduler tick still interrupts the loop CPUs" \
             "rcu_nocbs:RCU callbacks still run on the loop CPUs"; do
    name=${param%%:*}
    if [[ " $cmdline " == *" $name="* ]]; then
        pass "$name: $(sed -n "s/.*\<$name=\([^ ]*\).*/\1/p" <<<"$cmdline")"
    else
        warn "$name not set: ${param#*:}"
    fi
done
if [[ -n $cpus ]]; then
    outside=$(comm -23 <(expand_cpus "$cpus" | sort) <(expand_cpus "$isolated" | sort) | paste -sd, -)
    if [[ -z $outside ]]; then
        pass "loop CPUs $cpus are isolated"
    else
        warn "loop CPUs $outside are not isolated ($isolated): other tasks share them"
    fi
fi

governors=""
for file in "$ROOT"/sys/devices/system/cpu/cpu[0-9]*/cpufreq/scaling_governor; do
    [[ -r $file ]] || continue
    cpu=${file%/cpufreq/*}
    governors+="${cpu##*/}=$(read_file "$file") "
done
if [[ -z $governors ]]; then
    info "CPU governor: no cpufreq here (fixed frequency, firmware control, or a VM)"
elif [[ $(tr ' ' '\n' <<<"$governors" | grep -v '=performance$' | grep -c .) -eq 0 ]]; then
    pass "CPU governor: performance on every CPU"
else
    warn "CPU governor: ${governors% }: frequency changes add latency; set performance (cpupower frequency-set -g performance)"
fi
if [[ $cmdline =~ (processor\.max_cstate|intel_idle\.max_cstate|idle=poll) ]]; then
    pass "idle states limited on the kernel command line (${BASH_REMATCH[1]})"
else
    info "deep C-states allowed: if cyclictest shows wake-up spikes, add processor.max_cstate=1 intel_idle.max_cstate=1"
fi

# ------------------------------------------------------------------------------------ CAN links
interrupts=$(read_file "$ROOT/proc/interrupts")
for name in "${ifaces[@]}"; do
    net="$ROOT/sys/class/net/$name"
    if [[ ! -e $net ]]; then
        fail "CAN link $name: not present (adapter unplugged, driver not loaded, or another name: ip link)"
        continue
    fi
    if [[ $(read_file "$net/type") != 280 ]]; then
        fail "CAN link $name: exists but is not a CAN link (type $(read_file "$net/type"))"
        continue
    fi
    flags=$(read_file "$net/flags")
    if [[ -n $flags ]] && (( flags & 1 )); then
        pass "CAN link $name: up, mtu $(read_file "$net/mtu")"
    else
        warn "CAN link $name: down; bring it up with can-setup.sh (amber-hil-can.service)"
    fi
    device=""
    [[ -e $net/device ]] && device=$(readlink -f "$net/device")
    irqs=$(awk -v name="$name" '$0 ~ ("[ -]" name "([ -]|$)") { sub(":", "", $1); print $1 }' <<<"$interrupts")
    if [[ -n $irqs ]]; then
        for irq in $irqs; do
            affinity=$(read_file "$ROOT/proc/irq/$irq/smp_affinity_list")
            if [[ -n $isolated && -n $affinity && $(comm -12 <(expand_cpus "$affinity" | sort) <(expand_cpus "$isolated" | sort) | grep -c .) -eq 0 ]]; then
                warn "CAN link $name: IRQ $irq on CPUs $affinity, none of them isolated: pin it next to the loop (echo CPU > /proc/irq/$irq/smp_affinity_list)"
            else
                pass "CAN link $name: IRQ $irq on CPUs ${affinity:-?}"
            fi
            if thread=$(irq_thread "$irq"); then
                read -r thread_name thread_prio thread_pid <<<"$thread"
                if [[ $thread_prio =~ ^[0-9]+$ && $thread_prio -le $rtprio ]]; then
                    info "CAN link $name: IRQ thread $thread_name at FIFO $thread_prio, not above the loop's $rtprio: frames wait while the loop computes; consider chrt -f -p $((rtprio + 5 > 99 ? 99 : rtprio + 5)) $thread_pid"
                else
                    pass "CAN link $name: IRQ thread $thread_name at FIFO $thread_prio"
                fi
            fi
        done
    elif [[ -z $device ]]; then
        info "CAN link $name: virtual (no device, no IRQ)"
    elif [[ $device == */usb* ]]; then
        info "CAN link $name: USB adapter: its interrupts are the USB host controller's; pin that IRQ (see /proc/interrupts)"
    else
        warn "CAN link $name: no IRQ line named after it in /proc/interrupts; find the adapter's IRQ by driver name and check its affinity"
    fi
done

echo "rt-check: $n_pass pass, $n_warn warn, $n_fail fail"
[[ $n_fail -eq 0 ]]
