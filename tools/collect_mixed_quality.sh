#!/bin/bash
# Issue 26's datasets (ii) and (iii) (measured 76.4% and 42.0% successful; aimed at ~75% and ~50%):
# recipe seed 2's stage policies mixed with earlier versions from their training history
# (docs/offline.md, "Datasets of mixed quality"). Needs that run's folder, runs/recipe-seed2, with
# its held-out snapshots; the iterations named here are those of our run. Usage:
#   tools/collect_mixed_quality.sh      (MIXLINE=path/to/mixline to use another install)
set -euo pipefail
cd "$(dirname "$0")/.."  # the repository root
MIXLINE=${MIXLINE:-.venv/bin/mixline}
R=runs/recipe-seed2/train
H=checkpoints/heldout
for f in $R/grasp_lift $R/insert-retry1/$H/iter_001000.pt $R/insert/$H/iter_001600.pt $R/stir/$H/iter_001500.pt; do
  [ -e "$f" ] || { echo "collect_mixed_quality: $f not found (needs recipe seed 2's run folder)" >&2; exit 2; }
done
collect() {  # NAME SEED INSERT_VERSIONS STIR_VERSIONS: the JSON is written only when collection succeeds
  "$MIXLINE" collect --source policies --episodes 512 --seed "$2" --policy grasp_lift=$R/grasp_lift \
    --policy insert="$3" --policy stir="$4" --out runs/datasets/$1 --dataset-id mixline/coffee-full/$1-v0 \
    --overwrite --json --quiet > docs/results/datasets/$1.json.tmp
  mv docs/results/datasets/$1.json.tmp docs/results/datasets/$1.json
}
collect seed2-mix75 11 \
  $R/insert-retry1/$H/iter_001000.pt,$R/insert-retry1/$H/iter_000200.pt,$R/insert/$H/iter_001600.pt,$R/insert/$H/iter_000800.pt \
  $R/stir-retry1
collect seed2-mix50 12 \
  $R/insert-retry1/$H/iter_001000.pt,$R/insert/$H/iter_001600.pt,$R/insert/$H/iter_000800.pt \
  $R/stir-retry1/$H/iter_000200.pt,$R/stir-retry1/$H/iter_000100.pt,$R/stir/$H/iter_001500.pt
