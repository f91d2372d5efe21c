#!/usr/bin/env bash
# Make the certificates of the operator channel (docs/ops.md "Security"): a lab CA, a robot
# certificate (TLS server: the names operators connect to as subjectAltNames) and operator
# certificates (TLS clients: the common name is what the robot file's [ops] operators list).
# A fresh installation makes all three; later runs reuse the CA in the folder to add or renew
# certificates. Keys are EC P-256, created 0600 in a 0700 folder; nothing is ever overwritten
# without --force.
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: make-certs.sh [options]

  make-certs.sh --out DIR --robot amber3 --san amber3.lab,192.168.1.10 --operator alice
      a fresh installation: a new lab CA in DIR, the robot's and alice's certificates
  make-certs.sh --out DIR --operator bob
      one more operator, signed by the CA already in DIR

Options:
  --out DIR          folder of the CA and the certificates       (default ./amber-hil-certs)
  --robot NAME       make DIR/robot-NAME.{crt,key}; NAME is its common name (the robot's name)
  --san LIST         the robot's subjectAltNames, comma-separated host names and IP addresses:
                     every name or address operators use in tls/HOST:PORT (needed with --robot)
  --operator NAME    make DIR/operator-NAME.{crt,key} with common name NAME (repeatable)
  --days N           validity of the robot and operator certificates, days   (default 365)
  --ca-days N        validity of a new CA, days                               (default 3650)
  --ca-name TEXT     common name of a new CA                    (default "amber-hil lab CA")
  --force            replace existing certificates of the same names (renewal); never the CA
  -h, --help         this text

Names are letters, digits, '.', '_' and '-' (at most 64). The CA key (DIR/ca.key) signs every
certificate: keep it off the robot and off operators' laptops.
Exit status: 0 done, 1 openssl failed or a file exists (no --force), 2 bad usage.
EOF
}

out=./amber-hil-certs
robot=""
san=""
operators=()
days=365
ca_days=3650
ca_name="amber-hil lab CA"
force=0

die_usage() { echo "make-certs.sh: $1 (see --help)" >&2; exit 2; }
die() { echo "make-certs.sh: $1" >&2; exit 1; }
need_value() { [[ $# -ge 2 && -n $2 ]] || die_usage "$1 needs a value"; }
check_name() { [[ $2 =~ ^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$ ]] || die_usage "$1 '$2': use letters, digits, '.', '_', '-' (at most 64)"; }
check_days() { [[ $2 =~ ^[1-9][0-9]{0,4}$ ]] || die_usage "$1 '$2': a whole number of days, 1..99999"; }

while [[ $# -gt 0 ]]; do
    case $1 in
        --out) need_value "$@"; out=$2; shift 2 ;;
        --robot) need_value "$@"; check_name "$1" "$2"; robot=$2; shift 2 ;;
        --san) need_value "$@"; san=$2; shift 2 ;;
        --operator) need_value "$@"; check_name "$1" "$2"; operators+=("$2"); shift 2 ;;
        --days) need_value "$@"; check_days "$1" "$2"; days=$2; shift 2 ;;
        --ca-days) need_value "$@"; check_days "$1" "$2"; ca_days=$2; shift 2 ;;
        --ca-name) need_value "$@"; ca_name=$2; shift 2 ;;
        --force) force=1; shift ;;
        -h|--help) usage; exit 0 ;;
        *) die_usage "unknown argument '$1'" ;;
    esac
done

[[ -n $robot || ${#operators[@]} -gt 0 ]] || die_usage "nothing to make: give --robot NAME --san LIST and/or --operator NAME"
[[ -z $robot || -n $san ]] || die_usage "--robot needs --san (the host names / addresses operators connect to)"
[[ -z $san || -n $robot ]] || die_usage "--san belongs to --robot"
command -v openssl >/dev/null || die "openssl not found (apt-get install openssl)"

# subjectAltName entries: an IPv4/IPv6 literal becomes IP:, anything else DNS:.
san_ext=""
if [[ -n $robot ]]; then
    IFS=, read -r -a names <<<"$san"
    for name in "${names[@]}"; do
        if [[ $name =~ ^[0-9]{1,3}(\.[0-9]{1,3}){3}$ || $name =~ ^[0-9A-Fa-f:]+:[0-9A-Fa-f:]*$ ]]; then
            entry="IP:$name"
        elif [[ $name =~ ^[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?$ ]]; then
            entry="DNS:$name"
        else
            die_usage "--san entry '$name' is neither a host name nor an IP address"
        fi
        san_ext+=${san_ext:+,}$entry
    done
fi

umask 077
mkdir -p "$out"
chmod 700 "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

new_key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>"$tmp/err" || die "openssl genpkey: $(cat "$tmp/err")"; }

# sign KEY CRT CN DAYS EXTFILE: a CSR for CN, signed by the CA with the extensions in EXTFILE.
sign() {
    openssl req -new -key "$1" -subj "/CN=$3" -out "$tmp/req.csr" 2>"$tmp/err" || die "openssl req: $(cat "$tmp/err")"
    openssl x509 -req -in "$tmp/req.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAserial "$out/ca.srl" \
        -CAcreateserial -days "$4" -sha256 -extfile "$5" -out "$2" 2>"$tmp/err" || die "openssl x509: $(cat "$tmp/err")"
    chmod 644 "$2"
    openssl verify -CAfile "$out/ca.crt" "$2" >/dev/null 2>"$tmp/err" || die "openssl verify $2: $(cat "$tmp/err")"
}

# leaf BASENAME CN EKU [SAN]: BASENAME.key (0600) and BASENAME.crt, refused if present without --force.
leaf() {
    local key="$out/$1.key" crt="$out/$1.crt"
    if [[ $force -eq 0 && ( -e $key || -e $crt ) ]]; then
        die "$crt exists: give --force to renew it (docs/ops.md \"Rotating certificates\")"
    fi
    {
        echo "basicConstraints = critical, CA:FALSE"
        echo "keyUsage = critical, digitalSignature"
        echo "extendedKeyUsage = $3"
        echo "subjectKeyIdentifier = hash"
        echo "authorityKeyIdentifier = keyid"
        if [[ -n ${4:-} ]]; then echo "subjectAltName = $4"; fi
    } >"$tmp/leaf.ext"
    new_key "$tmp/new.key"
    sign "$tmp/new.key" "$tmp/new.crt" "$2" "$days" "$tmp/leaf.ext"
    mv -f "$tmp/new.key" "$key"
    mv -f "$tmp/new.crt" "$crt"
    echo "made $crt (CN=$2, $3, $days days) and $key"
}

if [[ -e $out/ca.key ]]; then
    [[ -e $out/ca.crt ]] || die "$out/ca.key without $out/ca.crt"
    echo "using the CA in $out ($(openssl x509 -in "$out/ca.crt" -noout -subject))"
else
    [[ ! -e $out/ca.crt ]] || die "$out/ca.crt without $out/ca.key"
    {
        echo "basicConstraints = critical, CA:TRUE, pathlen:0"
        echo "keyUsage = critical, keyCertSign, cRLSign"
        echo "subjectKeyIdentifier = hash"
    } >"$tmp/ca.ext"
    new_key "$out/ca.key"
    openssl req -new -key "$out/ca.key" -subj "/CN=$ca_name" -out "$tmp/ca.csr" 2>"$tmp/err" || die "openssl req: $(cat "$tmp/err")"
    openssl x509 -req -in "$tmp/ca.csr" -signkey "$out/ca.key" -days "$ca_days" -sha256 -extfile "$tmp/ca.ext" \
        -out "$out/ca.crt" 2>"$tmp/err" || die "openssl x509 (CA): $(cat "$tmp/err")"
    chmod 644 "$out/ca.crt"
    echo "made a new CA: $out/ca.crt (CN=$ca_name, $ca_days days) and $out/ca.key (keep it offline)"
fi

if [[ -n $robot ]]; then
    leaf "robot-$robot" "$robot" serverAuth "$san_ext"
fi
for name in "${operators[@]}"; do
    leaf "operator-$name" "$name" clientAuth
done

dir=$(cd "$out" && pwd)
echo
echo "next (docs/ops.md \"Security\"):"
if [[ -n $robot ]]; then
    echo "  robot: copy ca.crt, robot-$robot.crt, robot-$robot.key to /etc/amber-hil/ops/ (key: owner amber-hil, mode 0600)"
    echo "         and in /etc/amber-hil/robot.toml:  [ops] ca_certificate, certificate, private_key, operators = [...]"
fi
for name in "${operators[@]}"; do
    echo "  $name: copy ca.crt, operator-$name.crt, operator-$name.key to ~/.config/amber-hil/ (key mode 0600),"
    echo "         an [operator] table in ~/.config/amber-hil/operator.toml, and \"$name\" into the robot's [ops] operators"
done
echo "  the CA key $dir/ca.key signs new certificates: keep it on the admin's machine, not on the robot"
