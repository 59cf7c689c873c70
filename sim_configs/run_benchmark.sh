#!/usr/bin/env bash
# Run one nuPlan benchmark preset with a BeTop planner.
# Usage: sim_configs/run_benchmark.sh PRESET PLANNER [extra Hydra overrides...]
#   PRESET:  cls_nr_test14_hard | cls_r_test14_random | ols_test14_inter | ... (sim_configs/betop_benchmark/*.yaml)
#   PLANNER: betop | betop_pdm | pdm_closed
# Needs NUPLAN_DEVKIT_ROOT (and NUPLAN_DATA_ROOT / NUPLAN_MAPS_ROOT for the nuPlan builder);
# BETOP_CKPT (optional) is passed as the planner's checkpoint; BETOP_OUT (default ./results/nuplan).
set -euo pipefail
if [ "$#" -lt 2 ]; then
  sed -n '2,7p' "$0"; exit 2
fi
PRESET="$1"; PLANNER="$2"; shift 2
PRESETS="$(cd "$(dirname "${BASH_SOURCE[0]}")/betop_benchmark" && pwd)"
if [ ! -f "$PRESETS/$PRESET.yaml" ]; then
  echo "unknown preset '$PRESET'; presets: $(cd "$PRESETS" && ls *.yaml | sed 's/\.yaml//' | tr '\n' ' ')" >&2
  exit 2
fi
: "${NUPLAN_DEVKIT_ROOT:?set NUPLAN_DEVKIT_ROOT to the nuplan-devkit clone}"
# nuPlan's metric aggregator only reads metric files whose path names the challenge: without it
# the run ends with "No metric files found for aggregation!" and no final score
case "$PRESET" in
  cls_nr_*) CHALLENGE=closed_loop_nonreactive_agents ;;
  cls_r_*) CHALLENGE=closed_loop_reactive_agents ;;
  ols_*) CHALLENGE=open_loop_boxes ;;
esac
CKPT_ARGS=()
if [ -n "${BETOP_CKPT:-}" ] && [ "$PLANNER" != "pdm_closed" ]; then
  CKPT_ARGS=("planner.$PLANNER.checkpoint=$BETOP_CKPT")
fi
exec python "$NUPLAN_DEVKIT_ROOT/nuplan/planning/script/run_simulation.py" \
  "+betop_benchmark=$PRESET" "planner=$PLANNER" "${CKPT_ARGS[@]}" \
  "worker=sequential" "output_dir=${BETOP_OUT:-results/nuplan}/$PLANNER/$PRESET/$CHALLENGE" "$@"
