#!/bin/bash
# Issue 26 datasets (ii) ~75% and (iii) ~50%: recipe seed 2's stage policies from their training history
cd "$(dirname "$0")/.."  # the repository root
R=runs/recipe-seed2/train
H=checkpoints/heldout
mixline collect --source policies --episodes 512 --seed 11 \
  --policy grasp_lift=$R/grasp_lift \
  --policy insert=$R/insert-retry1/$H/iter_001000.pt,$R/insert-retry1/$H/iter_000200.pt,$R/insert/$H/iter_001600.pt,$R/insert/$H/iter_000800.pt \
  --policy stir=$R/stir-retry1 \
  --out runs/datasets/seed2-mix75 --dataset-id mixline/coffee-full/seed2-mix75-v0 --json > docs/results/datasets/seed2-mix75.json
mixline collect --source policies --episodes 512 --seed 12 \
  --policy grasp_lift=$R/grasp_lift \
  --policy insert=$R/insert-retry1/$H/iter_001000.pt,$R/insert/$H/iter_001600.pt,$R/insert/$H/iter_000800.pt \
  --policy stir=$R/stir-retry1/$H/iter_000200.pt,$R/stir-retry1/$H/iter_000100.pt,$R/stir/$H/iter_001500.pt \
  --out runs/datasets/seed2-mix50 --dataset-id mixline/coffee-full/seed2-mix50-v0 --json > docs/results/datasets/seed2-mix50.json
