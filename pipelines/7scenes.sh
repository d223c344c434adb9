#!/usr/bin/env bash
# 7Scenes with dgcloc: every scene, both routes. ROOT holds the raw scenes plus hloc's
# 7scenes_sfm_triangulated and 7scenes_densevlad_retrieval_top_10 (docs/datasets.md).
set -euo pipefail
ROOT=${1:?usage: pipelines/7scenes.sh DATASET_ROOT [MATCHER] [WEIGHTS]}
MATCHER=${2:-dgcgnn}
WEIGHTS=${3:+--weights $3}
dgcloc data check --dataset 7scenes --root "$ROOT" --route sfm
for route in sfm depth; do
  # shellcheck disable=SC2086
  dgcloc localize --dataset 7scenes --scene all --root "$ROOT" --route "$route" \
    --matcher "$MATCHER" $WEIGHTS --workdir "outputs/7scenes-$route"
done
runs=()
for d in outputs/7scenes-sfm/*/; do runs+=(--run "$(basename "$d")=$d"); done
dgcloc report --output outputs/7scenes-sfm/report "${runs[@]}" --title "7Scenes ($MATCHER)"
