#!/usr/bin/env bash
# The real fine-tune of a candidate pre-training (scripts/pretrain_candidate.sh NAME), measured the way the
# shipped default's was: calidet adapt's two cross-fitted folds on the 24 real dev frames (configs/
# finetune-real.yaml, the candidate's own world mixed in), their pooled out-of-fold detections by the
# official protocol, and each fold model refitted over /v1/recalibrate on 6 of the 12 real frames it
# never saw and judged on the other 6, both ways. Compare with the default's card ("out-of-fold" and
# "the fold models of calidet adapt").
#
#   bash scripts/adapt_candidate.sh NAME
#
# Reads runs/candidate-NAME/last.pt and data/kitti64-NAME (WORLD=DIR: the world it pre-trained on);
# writes runs/candidate-NAME-real (resumable: rerun after an interruption) and, in reports/candidate-NAME
# (REPORT=DIR elsewhere), adapt.json and real_refit_unseen/.
set -euo pipefail
[ $# -eq 1 ] || { sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 2; }
NAME=$1
CAL=${CAL:-.venv/bin/calidet}
PY=${PY:-.venv/bin/python}
REAL=${REAL:-../shared/data/real/kitti}
DATA=${WORLD:-data/kitti64-$NAME}
OUT=${REPORT:-reports/candidate-$NAME}
M=${METHODS:-temperature,isotonic,conformal,auto,affine+smoothed-isotonic,affine+smoothed-isotonic+conformal}
mkdir -p "$OUT"
[ -f "runs/candidate-$NAME-real/adapt.json" ] ||
  $CAL adapt --init "runs/candidate-$NAME/last.pt" --real "$REAL" --out "runs/candidate-$NAME-real" \
    --mix-data "$DATA" --folds-only
cp "runs/candidate-$NAME-real/adapt.json" "$OUT/adapt.json"
$PY benchmarks/real_refit.py --unseen "runs/candidate-$NAME-real" --real "$REAL/training" --methods "$M" \
  --out "$OUT/real_refit_unseen"
echo "$OUT: compare adapt.json's out_of_fold with models/default/README.md's out-of-fold section"
