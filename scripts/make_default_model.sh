#!/usr/bin/env bash
# Rebuilds models/default/ from nothing: data, training (resumable), export with calibrators, evaluation on
# held-out kitti64 and on nuscenes32, and the model card. Run from the repository root in the .venv.
# Training resumes from runs/default/last.pt if it is there: rerun this script after an interruption.
set -euo pipefail
CAL=${CAL:-.venv/bin/calidet}
[ -d data/kitti64/velodyne ] || $CAL simulate --profile kitti64 --frames 4000 --seed 0 --out data/kitti64
[ -d data/nuscenes32/velodyne ] || $CAL simulate --profile nuscenes32 --frames 2000 --seed 0 --out data/nuscenes32
$CAL train --config configs/default.yaml --data data/kitti64 --out runs/default --resume
$CAL export --checkpoint runs/default/last.pt --out models/default --data data/kitti64 --recal-split recal --name default
$CAL evaluate --bundle models/default --data data/kitti64 --split eval --out reports/default/kitti64_eval
$CAL evaluate --bundle models/default --data data/nuscenes32 --split eval --out reports/default/nuscenes32_eval
$CAL modelcard --bundle models/default \
  --report "kitti64 held-out=reports/default/kitti64_eval/metrics.json" \
  --report "nuscenes32 (domain shift)=reports/default/nuscenes32_eval/metrics.json" \
  --command "calidet simulate --profile kitti64 --frames 4000 --seed 0 --out data/kitti64" \
  --command "calidet simulate --profile nuscenes32 --frames 2000 --seed 0 --out data/nuscenes32" \
  --command "calidet train --config configs/default.yaml --data data/kitti64 --out runs/default" \
  --command "calidet export --checkpoint runs/default/last.pt --out models/default --data data/kitti64 --recal-split recal --name default" \
  --command "calidet evaluate --bundle models/default --data data/kitti64 --split eval --out reports/default/kitti64_eval" \
  --command "calidet evaluate --bundle models/default --data data/nuscenes32 --split eval --out reports/default/nuscenes32_eval" \
  --command "# or all of it: bash scripts/make_default_model.sh" \
  --note "${CARD_NOTE:-The epoch times above include whatever else the machine ran meanwhile.}"
