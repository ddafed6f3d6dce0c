#!/usr/bin/env bash
# The whole pipeline on the default experiment at a small size (make demo).
set -euo pipefail
OUT=${1:-demo-out}
P=${PERCOPT:-.venv/bin/percopt}
CFG=configs/roundabout.yaml
rm -rf "$OUT"
mkdir -p "$OUT"

echo "== 1/5 gen-data: a small dataset"
$P gen-data "$CFG" --out "$OUT/data" --n 6000 --preview
echo "== 2/5 train: a short budget"
$P train "$CFG" --data "$OUT/data" --out "$OUT/model" --budget 60s
echo "== 3/5 simulate: the network in the loop, 4 episodes"
$P simulate "$CFG" --model "$OUT/model" --out "$OUT/run" --episodes 4 --set perception.kind=network
echo "== 4/5 report: figures and summary again from run.mcap alone"
$P report "$OUT/run" --force
echo "== 5/5 bounds: Theorem 1 with derived constants, checked against the run"
rc=0
$P bounds "$CFG" --derive --model "$OUT/model" --log "$OUT/run/run.mcap" --variant all || rc=$?
if [ "$rc" -gt 1 ]; then exit "$rc"; fi
[ "$rc" -eq 1 ] && echo "(bounds exit 1: the theorem certifies nothing for these constants; see docs/theory.md)"

echo
echo "demo outputs:"
echo "  dataset    $OUT/data   (preview: $OUT/data/preview.png)"
echo "  model      $OUT/model  (model.json, train.mcap)"
echo "  run log    $OUT/run/run.mcap   (open in Foxglove with docs/foxglove-layout.json)"
echo "  figures    $OUT/run/trajectory.png  $OUT/run/error.png  $OUT/run/bounds.png"
echo "  summary    $OUT/run/summary.json"
