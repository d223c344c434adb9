#!/usr/bin/env bash
# Cambridge Landmarks with dgcloc (GoMatch / DGC-GNN scenes: GreatCourt excluded).
# ROOT holds the PoseNet scenes plus CambridgeLandmarks_Colmap_Retriangulated_1024px and the
# NetVLAD pairs (docs/datasets.md). The README of DGC-GNN suggests θ = 0.7 here.
set -euo pipefail
ROOT=${1:?usage: pipelines/cambridge.sh DATASET_ROOT [MATCHER] [WEIGHTS]}
MATCHER=${2:-dgcgnn}
WEIGHTS=${3:+--weights $3}
dgcloc data check --dataset cambridge --root "$ROOT"
# shellcheck disable=SC2086
dgcloc localize --dataset cambridge --scene all --root "$ROOT" --matcher "$MATCHER" $WEIGHTS \
  --match-threshold 0.7 --workdir outputs/cambridge
runs=()
for d in outputs/cambridge/*/; do runs+=(--run "$(basename "$d")=$d"); done
dgcloc report --output outputs/cambridge/report "${runs[@]}" --title "Cambridge ($MATCHER)"
