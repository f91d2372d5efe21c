#!/bin/sh
# Redo docs/figures/walk.png: a short walk over CAN (virtual bus, default realistic plant), recorded,
# then drawn by `amber-hil plot` (its overview page). STEPS (default 4) and CONFIG (a robot file merged
# over the packaged one) are taken from the environment.
set -eu
cd "$(dirname "$0")/../.."
out=$(mktemp -d)
steps=${STEPS:-4}
if [ -n "${CONFIG:-}" ]; then
    .venv/bin/amber-hil sim --steps "$steps" --bus virtual --rrd "$out/walk" --config "$CONFIG" || true
else
    .venv/bin/amber-hil sim --steps "$steps" --bus virtual --rrd "$out/walk" || true
fi
.venv/bin/amber-hil plot "$out/walk" --out "$out/figures"
cp "$out/figures/overview.png" docs/figures/walk.png
echo "docs/figures/walk.png from $out/walk"
