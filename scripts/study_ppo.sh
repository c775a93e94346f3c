#!/usr/bin/env bash
# The study's numeric PPO setting (1M steps, 100 instances) for both tasks and SEEDS seeds,
# one after another, resumable: rerun it after an interruption and it continues.
#   bash scripts/study_ppo.sh [RUN_DIR] [SEEDS]
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-runs/study}
SEEDS=${2:-2}
for seed in $(seq 0 $((SEEDS - 1))); do
  for task in reaching pushing; do
    dir="$RUN/ppo/$task-numeric-seed$seed"
    if [ -f "$dir/manifest.json" ] && grep -q '"status": "finished"' "$dir/manifest.json"; then continue; fi
    flag=""; [ -f "$dir/manifest.json" ] && flag="--resume"
    .venv/bin/vcrl ppo --task "$task" --obs numeric --seed "$seed" --run "$RUN" --quiet $flag
  done
done
.venv/bin/vcrl eval --run "$RUN"
