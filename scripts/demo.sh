#!/usr/bin/env bash
# The whole pipeline on the default experiment at a small size (make demo).
set -euo pipefail
OUT=${1:-demo-out}
P=${PERCOPT:-.venv/bin/percopt}
CFG=configs/roundabout.yaml
rm -rf "$OUT"
mkdir -p "$OUT"

echo "== 1/6 gen-data: a small dataset"
$P gen-data "$CFG" --out "$OUT/data" --n 6000 --preview
echo "== 2/6 train: 300 steps (a short, reproducible run; the default is train.steps = 10,000)"
$P train "$CFG" --data "$OUT/data" --out "$OUT/model" --steps 300
echo "== 3/6 simulate: the network in the loop, 4 episodes"
$P simulate "$CFG" --model "$OUT/model" --out "$OUT/run" --episodes 4 --set perception.kind=network
echo "== 4/6 report: figures and summary again from run.mcap alone"
$P report "$OUT/run" --force
echo "== 5/6 bounds: Theorem 1 with derived constants, checked against the run"
rc=0
$P bounds "$CFG" --derive --model "$OUT/model" --log "$OUT/run/run.mcap" --variant all || rc=$?
if [ "$rc" -gt 1 ]; then exit "$rc"; fi
[ "$rc" -eq 1 ] && echo "(bounds exit 1: the theorem certifies nothing for these constants; see docs/theory.md)"

echo "== 6/6 a certified roundabout: configs/certified.yaml, the route Theorem 1 certifies (docs/theory.md)"
CERT=configs/certified.yaml
NOISE="--set perception.kind=noisy --set perception.noise=0.02 --set bounds.eps.kind=sup"
$P simulate "$CERT" --out "$OUT/certified" --episodes 4 $NOISE
$P bounds "$CERT" --derive --log "$OUT/certified/run.mcap" $NOISE
echo "   (2 cm bounded noise in the network's place: certified a priori and for this run, the bounds sit above"
echo "    |z_k| in $OUT/certified/bounds.png; the same route with this demo's short-trained network:)"
$P simulate "$CERT" --model "$OUT/model" --out "$OUT/certified-net" --episodes 4 --set bounds.eps.delta=0.01
rc=0
$P bounds "$CERT" --derive --model "$OUT/model" --log "$OUT/certified-net/run.mcap" --set bounds.eps.delta=0.01 || rc=$?
if [ "$rc" -gt 1 ]; then exit "$rc"; fi
[ "$rc" -eq 1 ] && echo "(bounds exit 1: a 300-step network's errors are too large for the route; the lines above say which assumption and where)"

echo
echo "demo outputs:"
echo "  dataset    $OUT/data   (preview: $OUT/data/preview.png)"
echo "  model      $OUT/model  (model.json, train.mcap)"
echo "  run log    $OUT/run/run.mcap   (open in Foxglove with docs/foxglove-layout.json)"
echo "  figures    $OUT/run/trajectory.png  $OUT/run/error.png  $OUT/run/bounds.png"
echo "  certified  $OUT/certified/bounds.png  $OUT/certified/bounds.mcap (open with run.mcap in Foxglove)"
echo "  summary    $OUT/run/summary.json"
