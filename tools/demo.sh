#!/usr/bin/env bash
# Set up a fresh machine and run the main job: a four-bar benchmark bag through the
# pipeline (kc_bag fourbar -> process -> score -> plot), then the paper's study tables.
set -eu
source "$(dirname "$0")/env.sh"
cd "$ROOT"
OUT=${KC_DEMO_OUT:-$ROOT/out}
NOISE=${1:-sinusoidal}
mkdir -p "$OUT"
kc_bag warm   # the kernels, compiled once per install (tools/env.sh did it the first time)
kc_bag fourbar "$OUT/fourbar_$NOISE.mcap" --noise "$NOISE" --seed 0 --force
kc_bag process "$OUT/fourbar_$NOISE.mcap" "$OUT/fourbar_${NOISE}_kcp.mcap" \
  --params config/kc_node.yaml --force
kc_bag score "$OUT/fourbar_${NOISE}_kcp.mcap"
kc_bag plot "$OUT/fourbar_${NOISE}_kcp.mcap" --coordinates P1.x P2.y rocker \
  -o "$OUT/fourbar_${NOISE}_kcp.png"
echo
echo "== the paper's four-bar study (kc_benchmark)"
kc_benchmark
echo
echo "Files: $OUT/fourbar_$NOISE.mcap (input with ground truth),"
echo "       $OUT/fourbar_${NOISE}_kcp.mcap (processed), $OUT/fourbar_${NOISE}_kcp.png (plot)"
