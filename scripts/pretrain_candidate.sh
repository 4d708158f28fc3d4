#!/usr/bin/env bash
# A candidate pre-training, measured the way the default's pre-training was: a 3000-frame kitti64 world
# (today's simulator, optionally with profile fields set), the default's pre-training config, then the
# pre-trained bundle (simulated-recal calibrators, no real frame seen) scored on the real dev frames and on
# its own world's eval split. Compare with reports/default/pretrained_{real_dev,kitti64_eval}.
#
#   bash scripts/pretrain_candidate.sh NAME [CONFIG] [-- calidet simulate --set arguments]
#   bash scripts/pretrain_candidate.sh glass configs/default.yaml -- --set "building_setback=(0.0, 3.0)" \
#       --set yard_fence=0 --set "yard_bushes=(0, 0)" --set traffic=0.7 --set vehicle_refl_spread=0 \
#       --set detect_power=0.0012 --set parking_lot_share=0.05
#
# Writes data/kitti64-NAME, runs/candidate-NAME (checkpoint, resumable: rerun after an interruption),
# runs/candidate-NAME-pretrained (the bundle) and reports/candidate-NAME/ (metrics and reliability diagrams
# only; REPORT=DIR writes them elsewhere). WORLD=DIR trains on an existing world instead of simulating one
# (WORLD=data/kitti64: the default's own world).
set -euo pipefail
[ $# -ge 1 ] || { sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 2; }
NAME=$1
shift
CONFIG=configs/default.yaml
if [ $# -ge 1 ] && [ "$1" != "--" ]; then
  CONFIG=$1
  shift
fi
[ $# -ge 1 ] && [ "$1" = "--" ] && shift
CAL=${CAL:-.venv/bin/calidet}
REAL=${REAL:-../shared/data/real/kitti}
DATA=${WORLD:-data/kitti64-$NAME}
if [ -z "${WORLD:-}" ]; then
  $CAL simulate --profile kitti64 --frames 3000 --seed 0 --out "$DATA" "$@"
  { git rev-parse --short HEAD 2>/dev/null || echo unrecorded; } > "$DATA/SIMULATOR_COMMIT"
fi
OUT=${REPORT:-reports/candidate-$NAME}
$CAL train --config "$CONFIG" --data "$DATA" --out "runs/candidate-$NAME" --resume
[ -f "runs/candidate-$NAME-pretrained/manifest.json" ] ||
  $CAL export --checkpoint "runs/candidate-$NAME/last.pt" --out "runs/candidate-$NAME-pretrained" --data "$DATA" \
    --recal-split recal --name "candidate-$NAME"
$CAL evaluate --bundle "runs/candidate-$NAME-pretrained" --data "$REAL" --split dev --out "$OUT/pretrained_real_dev"
$CAL evaluate --bundle "runs/candidate-$NAME-pretrained" --data "$DATA" --split eval --out "$OUT/pretrained_kitti64_eval"
cp "runs/candidate-$NAME/history.json" "$OUT/history.json"
rm -rf "$OUT"/*/results "$OUT"/*/samples.npz  # metrics and reliability diagrams only
echo "$OUT: compare with reports/default/pretrained_real_dev and pretrained_kitti64_eval"
