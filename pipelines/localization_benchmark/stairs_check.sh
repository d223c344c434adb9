#!/usr/bin/env bash
# The shared 7Scenes stairs sample, both routes, every matcher, with the default verification:
# the refusal check of docs/localization_benchmark.md ("Verification with a margin").
#   bash pipelines/localization_benchmark/stairs_check.sh [OUT]   (default outputs/stairs-check)
set -u
out=$(realpath -m "${1:-outputs/stairs-check}")
shared=${DGCLOC_SHARED:-$(dirname "$0")/../../../shared}
export DGCLOC_DATA="$out/data"
rm -rf "$DGCLOC_DATA" && mkdir -p "$DGCLOC_DATA/7scenes"
cp -r "$shared/data/real/7scenes_stairs_kapture" "$DGCLOC_DATA/7scenes/stairs"
dgcloc data triangulate --scene stairs
for route in sfm depth; do
  for matcher in sift-nn dgcgnn lighterglue xfeat-nn; do
    echo "=== route $route, $matcher"
    dgcloc localize --dataset 7scenes --scene stairs --route "$route" --matcher "$matcher" \
      --workdir "$out/$route-$matcher" 2>&1 | grep -E "^localized|^error|within"
  done
done
