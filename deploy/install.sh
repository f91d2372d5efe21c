#!/usr/bin/env bash
# Install amber-hil on the robot PC: a venv in /opt/amber-hil, the robot file in /etc/amber-hil, the
# CAN and controller units in /etc/systemd/system. Idempotent: a second run changes nothing that is
# already right, and never overwrites an edited robot file. See deploy/README.md.
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: install.sh [options]

  --prefix DIR     install root: DIR/venv, DIR/bin, DIR/share     (default /opt/amber-hil)
  --etc DIR        configuration: robot.toml, amber-hil.env        (default /etc/amber-hil)
  --unit-dir DIR   systemd units                                   (default /etc/systemd/system)
  --user NAME      system user the controller runs as              (default amber-hil)
  --python PY      python for the venv, 3.10-3.12                  (default python3)
  --source DIR     the amber-hil source tree                       (default: this script's repo)
  --no-venv        files and units only; leave the venv alone
  --no-user        do not create the system user
  --enable-can     enable amber-hil-can.service at boot (the controller is never enabled here)
  --dry-run        print what would change; change nothing
  -h, --help       this text
EOF
}

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
prefix=/opt/amber-hil
etc=/etc/amber-hil
unit_dir=/etc/systemd/system
user=amber-hil
python=python3
source_dir=$(dirname "$here")
venv=1
make_user=1
enable_can=0
dry_run=0

die_usage() { echo "install.sh: $1 (see --help)" >&2; exit 2; }
die() { echo "install.sh: $1" >&2; exit 1; }
need_value() { [[ $# -ge 2 && -n $2 ]] || die_usage "$1 needs a value"; }

while [[ $# -gt 0 ]]; do
    case $1 in
        --prefix) need_value "$@"; prefix=$2; shift 2 ;;
        --etc) need_value "$@"; etc=$2; shift 2 ;;
        --unit-dir) need_value "$@"; unit_dir=$2; shift 2 ;;
        --user) need_value "$@"; user=$2; shift 2 ;;
        --python) need_value "$@"; python=$2; shift 2 ;;
        --source) need_value "$@"; source_dir=$2; shift 2 ;;
        --no-venv) venv=0; shift ;;
        --no-user) make_user=0; shift ;;
        --enable-can) enable_can=1; shift ;;
        --dry-run) dry_run=1; shift ;;
        -h|--help) usage; exit 0 ;;
        *) die_usage "unknown argument $1" ;;
    esac
done
for dir in "$prefix" "$etc" "$unit_dir"; do
    [[ $dir == /* ]] || die_usage "$dir: give absolute paths"
done
[[ $user =~ ^[a-z_][a-z0-9_-]*$ ]] || die_usage "--user $user: not a valid user name"
for file in pyproject.toml deploy/robot.toml deploy/README.md deploy/can-setup.sh deploy/rt-check.sh \
            deploy/systemd/amber-hil.service deploy/systemd/amber-hil-can.service; do
    [[ -f $source_dir/$file ]] || die "--source $source_dir: not an amber-hil source tree (no $file)"
done
source_dir=$(cd "$source_dir" && pwd)

changed_units=0
copied=0

# Run a command, or only show it on --dry-run.
act() {
    if [[ $dry_run -eq 1 ]]; then
        echo "would run: $*"
    else
        echo "+ $*"
        "$@"
    fi
}

# The nearest existing ancestor of $1 must be writable, or nothing below it can be installed.
check_writable() {
    local dir=$1
    while [[ ! -e $dir ]]; do dir=$(dirname "$dir"); done
    [[ -w $dir ]] || die "cannot write under $dir: run as root (sudo), or choose --prefix/--etc/--unit-dir"
}

# install_file SRC DEST MODE: copy when DEST is missing or differs; sets `copied` to 1 when it did.
# (Never call it in a condition: `set -e` is off there, and a failed copy must stop the install.)
install_file() {
    local src=$1 dest=$2 mode=$3
    copied=0
    if [[ -f $dest ]] && cmp -s "$src" "$dest"; then
        echo "unchanged: $dest"
        return 0
    fi
    act install -D -m "$mode" "$src" "$dest"
    copied=1
}

# A unit with the install's paths and user written in place of the defaults.
render_unit() {
    sed -e "s|/opt/amber-hil|$prefix|g" -e "s|/etc/amber-hil|$etc|g" \
        -e "s|^User=amber-hil\$|User=$user|" -e "s|^Group=amber-hil\$|Group=$user|" "$1"
}

systemd_running() { [[ -d /run/systemd/system ]]; }

if [[ $dry_run -eq 0 ]]; then
    for dir in "$prefix" "$etc" "$unit_dir"; do check_writable "$dir"; done
fi
echo "amber-hil install: source $source_dir -> prefix $prefix, config $etc, units $unit_dir$([[ $dry_run -eq 1 ]] && echo ' (dry run)')"

# 1. The venv with the package (pin, osqp, python-can, ... as bounded in pyproject.toml).
if [[ $venv -eq 1 ]]; then
    version=$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])') \
        || die "--python $python: not runnable"
    [[ $version =~ ^3\.(10|11|12)$ ]] || die "--python $python is $version; amber-hil needs Python 3.10-3.12"
    if [[ -x $prefix/venv/bin/python ]]; then
        echo "unchanged: venv $prefix/venv"
    else
        act "$python" -m venv "$prefix/venv"
    fi
    # pip leaves an up-to-date install as it is; a changed source is reinstalled.
    act "$prefix/venv/bin/python" -m pip install --quiet --upgrade "$source_dir"
fi

# 2. Scripts the units run, and the README they point to.
install_file "$source_dir/deploy/can-setup.sh" "$prefix/bin/can-setup.sh" 0755
install_file "$source_dir/deploy/rt-check.sh" "$prefix/bin/rt-check.sh" 0755
install_file "$source_dir/deploy/README.md" "$prefix/share/README.md" 0644

# 3. Configuration: the robot file is the operator's once installed (offsets are calibrated in it).
if [[ ! -f $etc/robot.toml ]]; then
    act install -D -m 0644 "$source_dir/deploy/robot.toml" "$etc/robot.toml"
elif cmp -s "$source_dir/deploy/robot.toml" "$etc/robot.toml"; then
    echo "unchanged: $etc/robot.toml"
else
    echo "kept: $etc/robot.toml differs from the packaged one (edited?); the packaged one goes to robot.toml.new"
    install_file "$source_dir/deploy/robot.toml" "$etc/robot.toml.new" 0644
fi
if [[ -f $etc/amber-hil.env ]]; then
    echo "unchanged: $etc/amber-hil.env"
elif [[ $dry_run -eq 1 ]]; then
    echo "would write: $etc/amber-hil.env"
else
    mkdir -p "$etc"
    cat >"$etc/amber-hil.env" <<'EOF'
# Extra flags for `amber-hil run` in amber-hil.service, e.g. AMBER_HIL_RUN_ARGS="--controller hold"
AMBER_HIL_RUN_ARGS=
EOF
    echo "+ wrote $etc/amber-hil.env"
fi

# 4. Units, rendered with this install's paths.
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for unit in amber-hil-can.service amber-hil.service; do
    render_unit "$source_dir/deploy/systemd/$unit" >"$tmp/$unit"
    install_file "$tmp/$unit" "$unit_dir/$unit" 0644
    changed_units=$((changed_units | copied))
done

# 5. The user the controller runs as (no login, no home beyond its state directory).
if [[ $make_user -eq 1 ]]; then
    if id -u "$user" >/dev/null 2>&1; then
        echo "unchanged: user $user"
    else
        act useradd --system --user-group --home-dir /var/lib/amber-hil --no-create-home \
            --shell /usr/sbin/nologin "$user"
    fi
fi

# 6. Tell systemd.
if systemd_running; then
    if [[ $changed_units -eq 1 ]]; then
        act systemctl daemon-reload
    fi
    if [[ $enable_can -eq 1 ]]; then
        act systemctl enable amber-hil-can.service
    fi
elif [[ $changed_units -eq 1 || $enable_can -eq 1 ]]; then
    echo "note: systemd is not running here; run 'systemctl daemon-reload' on the robot PC"
fi

cat <<EOF
next: check the robot file ($etc/robot.toml: drive offsets), then
  $prefix/bin/rt-check.sh --cpus 3          # PREEMPT_RT, limits, isolation, CAN IRQs
  systemctl start amber-hil-can.service     # CAN FD links up
  systemctl start amber-hil.service         # the controller (never started at boot by this script)
EOF
