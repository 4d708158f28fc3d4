#!/usr/bin/env bash
# The real fine-tune of a candidate pre-training (scripts/pretrain_candidate.sh NAME), measured the way the
# shipped default's was: calidet adapt's two cross-fitted folds on the 24 real dev frames (configs/
# finetune-real.yaml, the candidate's own world mixed in), their pooled out-of-fold detections by the
# official protocol, and each fold model refitted over /v1/recalibrate on 6 of the 12 real frames it
# never saw and judged on the other 6, both ways. Compare with the default's card ("out-of-fold" and
# "the fold models of calidet adapt").
#
#   bash scripts/adapt_candidate.sh NAME
#   CONFIG=configs/finetune-real-noaug.yaml TAG=noaug bash scripts/adapt_candidate.sh NAME
#
# Reads runs/candidate-NAME/last.pt and data/kitti64-NAME (WORLD=DIR: the world it pre-trained on);
# writes runs/candidate-NAME-real[-TAG] (resumable: rerun after an interruption) and, in
# reports/candidate-NAME[/TAG] (REPORT=DIR elsewhere), adapt.json and real_refit_unseen/. CONFIG= names
# another fine-tuning config (an ablation), TAG= keeps its runs and reports apart.
set -euo pipefail
[ $# -eq 1 ] || { sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 2; }
NAME=$1
CAL=${CAL:-.venv/bin/calidet}
PY=${PY:-.venv/bin/python}
REAL=${REAL:-../shared/data/real/kitti}
DATA=${WORLD:-data/kitti64-$NAME}
TAG=${TAG:-}
OUT=${REPORT:-reports/candidate-$NAME${TAG:+/$TAG}}
RUN=runs/candidate-$NAME-real${TAG:+-$TAG}
CONFIG=${CONFIG:-configs/finetune-real.yaml}
M=${METHODS:-temperature,isotonic,conformal,auto,affine+smoothed-isotonic,affine+smoothed-isotonic+conformal}
mkdir -p "$OUT"
[ -f "$RUN/adapt.json" ] ||
  $CAL adapt --config "$CONFIG" --init "runs/candidate-$NAME/last.pt" --real "$REAL" --out "$RUN" \
    --mix-data "$DATA" --folds-only
cp "$RUN/adapt.json" "$OUT/adapt.json"
$PY benchmarks/real_refit.py --unseen "$RUN" --real "$REAL/training" --methods "$M" \
  --out "$OUT/real_refit_unseen"
echo "$OUT: compare adapt.json's out_of_fold with models/default/README.md's out-of-fold section"
