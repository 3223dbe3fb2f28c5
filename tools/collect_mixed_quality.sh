#!/bin/bash
# Issue 26's datasets (ii) and (iii), aimed at ~75% and ~50% whole-task success: one recipe run's
# stage policies mixed with earlier versions from their training history, robomimic-style
# (docs/offline.md, "Datasets of mixed quality"). Each env of the collection acts with one of a
# stage's listed versions (a version listed twice drives twice the envs). Usage:
#   tools/collect_mixed_quality.sh [RUN]     (default RUN: runs/recipe-seed2-grip)
# RUN is a `mixline run` folder with its held-out snapshots (train/<stage>/checkpoints/heldout/).
# The iterations below are those of our recipe seed 2 run on the 70 N grasp
# (`mixline run --preset cpu --seed 2 --out runs/recipe-seed2-grip`, 05a7b4a); their held-out
# success in training (64 starts) is in the comments. MIXLINE=path/to/mixline uses another install.
set -euo pipefail
cd "$(dirname "$0")/.."  # the repository root
MIXLINE=${MIXLINE:-.venv/bin/mixline}
RUN=${1:-runs/recipe-seed2-grip}
R=$RUN/train
H=checkpoints/heldout
NAME=$(basename "$RUN")
INSERT_300=$R/insert/$H/iter_000300.pt  # held-out 0.875
INSERT_200=$R/insert/$H/iter_000200.pt  # held-out 0.0
STIR_900=$R/stir/$H/iter_000900.pt      # held-out 0.41
for f in $R/grasp_lift $R/insert $R/stir $INSERT_300 $INSERT_200 $STIR_900; do
  [ -e "$f" ] || { echo "collect_mixed_quality: $f not found (needs the run folder $RUN)" >&2; exit 2; }
done
collect() {  # NAME SEED INSERT_VERSIONS STIR_VERSIONS: the JSON is written only when collection succeeds
  "$MIXLINE" collect --source policies --episodes 512 --seed "$2" --policy grasp_lift=$R/grasp_lift \
    --policy insert="$3" --policy stir="$4" --out runs/datasets/$1 --dataset-id mixline/coffee-full/$1-v0 \
    --overwrite --json --quiet > docs/results/datasets/$1.json.tmp
  mv docs/results/datasets/$1.json.tmp docs/results/datasets/$1.json
}
# (ii): insert (1 + 0.875) / 2, stir (1 + 1 + 0.41) / 3: about 0.94 x 0.80 = 75% with stage 1 at ~98%
collect "$NAME-mix75" 11 "$R/insert,$INSERT_300" "$R/stir,$R/stir,$STIR_900"
# (iii): insert (1 + 0.875 + 0) / 3, stir as (ii): about 0.63 x 0.80 = 50%
collect "$NAME-mix50" 12 "$R/insert,$INSERT_300,$INSERT_200" "$R/stir,$R/stir,$STIR_900"
