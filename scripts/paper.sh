#!/usr/bin/env bash
# The paper's Sec. 5 in one command (make paper): data, training, the closed loop with the
# network, Fig. 2, Fig. 3 and the Theorem 1 table, into OUT (docs/paper.md).
#
#   scripts/paper.sh [OUT=paper-out] [N=94500] [BUDGET=5m] [--set KEY=VALUE ...]
#
# BUDGET caps training's wall clock; pass "" to let train.steps alone decide.
#
# Extra --set overrides go to every step (the tests use them to shorten the run).
set -euo pipefail
OUT=${1:-paper-out}
N=${2:-94500}
BUDGET=${3:-5m}
shift $(( $# < 3 ? $# : 3 ))
SETS=("$@")
P=${PERCOPT:-.venv/bin/percopt}
CFG=${PAPER_CONFIG:-configs/paper.yaml}
THREADS=${PAPER_THREADS:-}
T=()
[ -n "$THREADS" ] && T=(--threads "$THREADS")

rm -rf "$OUT"
mkdir -p "$OUT/work"
echo "== 1/4 gen-data: $N images of the paper's scene"
$P gen-data "$CFG" --out "$OUT/work/data" --n "$N" "${T[@]}" "${SETS[@]}"
# BUDGET is a wall-clock cap for train (an empty BUDGET: train.steps alone decides when it stops).
B=()
[ -n "$BUDGET" ] && B=(--budget "$BUDGET")
echo "== 2/4 train: the cell classifier (model.preset: paper), budget ${BUDGET:-none (train.steps)}"
$P train "$CFG" --data "$OUT/work/data" --out "$OUT/work/model" "${B[@]}" --quiet "${T[@]}" "${SETS[@]}"
echo "== 3/4 simulate: the network in the loop and the perfect-state twin"
rc=0
$P simulate "$CFG" --model "$OUT/work/model" --out "$OUT/work/run" "${T[@]}" "${SETS[@]}" || rc=$?
if [ "$rc" -gt 1 ]; then exit "$rc"; fi
echo "== 4/4 bounds: Theorem 1, constants derived from the loop and the model, against the run"
brc=0
$P bounds "$CFG" --derive --model "$OUT/work/model" --log "$OUT/work/run/run.mcap" --variant all "${SETS[@]}" \
  > "$OUT/theorem1.txt" || brc=$?
if [ "$brc" -gt 1 ]; then exit "$brc"; fi
jrc=0
$P bounds "$CFG" --derive --model "$OUT/work/model" --log "$OUT/work/run/run.mcap" --variant all --json "${SETS[@]}" \
  > "$OUT/theorem1.json" 2>/dev/null || jrc=$?
if [ "$jrc" -gt 1 ]; then exit "$jrc"; fi
cp "$OUT/work/run/trajectory.png" "$OUT/fig2-trajectories.png"
cp "$OUT/work/run/error.png" "$OUT/fig3-tracking-error.png"
cp "$OUT/work/run/bounds.png" "$OUT/theorem1-bound.png"
cp "$OUT/work/run/summary.json" "$OUT/summary.json"
cat "$OUT/theorem1.txt"
echo
echo "paper outputs in $OUT:"
echo "  fig2-trajectories.png   Fig. 2: the path with perception (blue) and with the perfect state (yellow)"
echo "  fig3-tracking-error.png Fig. 3: |r(t) - r*(t)| of both loops, waypoint switches dotted"
echo "  theorem1.txt / .json    the Theorem 1 table (printed, corrected, tight), checked against the run"
echo "  theorem1-bound.png      the bound over the run's |z_k|"
echo "  summary.json            faults, holds (at most perception.max_held in a row), clearances, errors of both loops"
echo "  work/                   the dataset, the model (train.mcap) and the run (run.mcap: open it in Foxglove)"
[ "$rc" -eq 1 ] && echo "(simulate exit 1: an episode did not end ok; see summary.json)"
[ "$brc" -eq 1 ] && echo "(bounds exit 1: the theorem certifies nothing for these constants; see docs/theory.md)"
exit 0
