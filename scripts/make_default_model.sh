#!/usr/bin/env bash
# Rebuilds models/default/ from nothing: simulated data, pre-training on kitti64 (resumable), few-shot
# adaptation on the real KITTI dev frames (2-fold cross-fitted, then all frames; resumable), export with
# the real-domain calibrators, evaluation on held-out kitti64, nuscenes32 and the real frames, the model card.
# Run from the repository root in the .venv; rerun after an interruption: every step resumes or is skipped.
# REAL points at the real KITTI root (read in place, never copied).
# The shipped models/default was made by this recipe on 4b92e8b's simulator with four profile fields set
# (calidet simulate --set): 1f78af7's layout (no front yards, the traffic of then) with the kerbside
# headings of 660d7a5 and the car windows of e04dad7, which pass 40 % of the rays. Today's code writes that
# world bit for bit with three more fields set back (alike car paint, the detection threshold and the
# parking-lot share of then, changed after the default was trained; frames 0-1 of the world the default
# trained on are pinned by tests/detector/test_sim.py), so with no data/kitti64 yet the script writes the
# shipped default's world, not today's (front yards since a71cdf9, paint that differs from car to car).
# TODAYS_WORLD=1 writes today's instead. The previous default (ONNX 12aace8d) trained on 1f78af7's world:
# add --set parked_with_traffic=None --set glass_transmit=0 to the seven. data/kitti64/SIMULATOR_COMMIT
# records the commit and the settings for the model card; an existing data/kitti64 is kept as it is
# (SIM_COMMIT= names its simulator if the file is missing). CARD_ONLY=1 skips steps 1-4 and 5's rebuild: only the card, from the committed
# reports (reports/default/adapt.json is the copy step 2 makes of runs/real/adapt.json).
set -euo pipefail
CAL=${CAL:-.venv/bin/calidet}
REAL=${REAL:-../shared/data/real/kitti}
# shell words, single-quoted where they hold anything but plain characters (for the card and the record)
words() { for a in "$@"; do case $a in *[!A-Za-z0-9_=.,/:-]*) printf "'%s' " "$a" ;; *) printf '%s ' "$a" ;; esac; done; }
WORLD=(--set "building_setback=(0.0, 3.0)" --set yard_fence=0 --set "yard_bushes=(0, 0)" --set traffic=0.7
  --set vehicle_refl_spread=0 --set detect_power=0.0012 --set parking_lot_share=0.05)
[ "${TODAYS_WORLD:-0}" = 1 ] && WORLD=()
W=$(words "${WORLD[@]}")
W=${W% }
CARD_ONLY=${CARD_ONLY:-0}
PY=${PY:-.venv/bin/python}
M=temperature,isotonic,conformal,auto,affine+smoothed-isotonic,affine+smoothed-isotonic+conformal
if [ "$CARD_ONLY" != 1 ] && ! { [ -f data/kitti64/ImageSets/eval.txt ] && [ -f data/kitti64/calib/002999.txt ]; }; then
  $CAL simulate --profile kitti64 --frames 3000 --seed 0 --out data/kitti64 "${WORLD[@]}"
  # which simulator wrote this world (outside a git checkout: unrecorded), and with which settings
  { git rev-parse --short HEAD 2>/dev/null || echo unrecorded; } | tr -d '\n' > data/kitti64/SIMULATOR_COMMIT
  [ ${#WORLD[@]} -eq 0 ] || echo " with the shipped default's world settings ($W)" >> data/kitti64/SIMULATOR_COMMIT
fi
SIM_CMD="calidet simulate --profile kitti64 --frames 3000 --seed 0 --out data/kitti64 $W"
SIM_COMMIT=${SIM_COMMIT:-$(cat data/kitti64/SIMULATOR_COMMIT 2>/dev/null || echo "unrecorded")}
if [ "$CARD_ONLY" != 1 ]; then  # steps 1-4, up to the "fi" after step 4
[ -f data/nuscenes32/calib/001999.txt ] ||
  $CAL simulate --profile nuscenes32 --frames 2000 --seed 0 --out data/nuscenes32

# 1. pre-training on the simulated world; its bundle (simulated-recal calibrators) is the recipe's middle row
$CAL train --config configs/default.yaml --data data/kitti64 --out runs/default --resume
[ -f runs/pretrained/manifest.json ] ||
  $CAL export --checkpoint runs/default/last.pt --out runs/pretrained --data data/kitti64 --recal-split recal --name pretrained
$CAL evaluate --bundle runs/pretrained --data "$REAL" --split dev --out reports/default/pretrained_real_dev
$CAL evaluate --bundle runs/pretrained --data data/kitti64 --split eval --out reports/default/pretrained_kitti64_eval

# 2. few-shot real adaptation: out-of-fold figures in runs/real/adapt.json, the shipped fine-tune runs/real/all
[ -f runs/real/adapt.json ] ||
  $CAL adapt --init runs/default/last.pt --real "$REAL" --out runs/real --mix-data data/kitti64
cp runs/real/adapt.json reports/default/adapt.json  # the out-of-fold record, kept with the reports

# 3. the shipped bundle: calibrators fitted on the out-of-fold real samples (the fit /v1/recalibrate runs), each kept only where its cross-fit beat none
$CAL export --checkpoint runs/real/all/last.pt --out models/default --samples runs/real/oof_samples.npz --cross-fit runs/real/adapt.json --name default
$CAL evaluate --bundle models/default --data data/kitti64 --split eval --out reports/default/kitti64_eval
$CAL evaluate --bundle models/default --data data/nuscenes32 --split eval --limit 500 --out reports/default/nuscenes32_eval
$CAL evaluate --bundle models/default --data "$REAL" --split dev --out reports/default/real_dev_seen

# 4. a user's refit on real frames over /v1/recalibrate, judged on frames neither the model nor the refit saw
$PY benchmarks/real_refit.py --bundle runs/pretrained --real "$REAL/training" --both-halves --methods "$M" --out reports/default/real_refit_pretrained
$PY benchmarks/real_refit.py --unseen runs/real --real "$REAL/training" --methods "$M" --out reports/default/real_refit_unseen
fi

$CAL modelcard --bundle models/default \
  --adapt reports/default/adapt.json \
  --stage "first default (first simulator, reflectance input; its own kitti64 world)=${OLD_REAL:-reports/previous/real_dev/metrics.json},${OLD_SIM:-reports/previous/kitti64_eval/metrics.json}" \
  --stage "default of 12-13 02:40: 3 + 2 epochs on 6028e38's world, then the real fine-tune (real in-sample; 6028e38's kitti64)=reports/previous-3+2/real_dev_seen/metrics.json,reports/previous-3+2/kitti64_eval/metrics.json" \
  --stage "661d60a9 pre-trained: 3 + 10 epochs on 6028e38's world (kitti64 of 6028e38)=reports/previous-661d60a9/pretrained_real_dev/metrics.json,reports/previous-661d60a9/pretrained_kitti64_eval/metrics.json" \
  --stage "661d60a9's pre-training + the real fine-tune, simulated mix 0.5 (not shipped; real in-sample; kitti64 of 6028e38)=reports/default-mix05/real_dev_seen/metrics.json,reports/default-mix05/kitti64_eval/metrics.json" \
  --stage "661d60a9's pre-training + the real fine-tune, mix 2.0, lr 0.0005 (that is 661d60a9, the previous default; real in-sample; 1f78af7's kitti64, not trained on)=reports/previous-661d60a9/real_dev_seen/metrics.json,reports/previous-661d60a9/kitti64_eval_1f78af7/metrics.json" \
  --stage "d387d7f5: the same recipe on 0c0d0d7's world (dark vehicles; not shipped; real in-sample; its own kitti64)=reports/candidate-newworld/real_dev_seen/metrics.json,reports/candidate-newworld/kitti64_eval/metrics.json" \
  --stage "12aace8d pre-trained on 1f78af7's world (+ KITTI-like layout, car body inset), 3 + 10 epochs: no real frame seen=reports/previous-12aace8d/pretrained_real_dev/metrics.json,reports/previous-12aace8d/pretrained_kitti64_eval/metrics.json" \
  --stage "+ the real fine-tune, mix 2.0, lr 0.0005 (that is 12aace8d, the previous default; real in-sample; 1f78af7's kitti64)=reports/previous-12aace8d/real_dev_seen/metrics.json,reports/previous-12aace8d/kitti64_eval/metrics.json" \
  --stage "not shipped: pre-trained on a71cdf9's world (front yards) by the same recipe: no real frame seen; its own kitti64=reports/candidate-frontyards/pretrained_real_dev/metrics.json,reports/candidate-frontyards/pretrained_kitti64_eval/metrics.json" \
  --stage "not shipped: pre-trained on 1f78af7's world with ground-truth sampling (configs/default-gtsample.yaml, the sampler before ground alignment): no real frame seen=reports/ablation-gtsample-pretrain/pretrained_real_dev/metrics.json,reports/ablation-gtsample-pretrain/pretrained_kitti64_eval/metrics.json" \
  --stage "pre-trained on 1f78af7's world + kerbside headings + windows passing 40 % of the rays (4b92e8b, four --set values), 3 + 10 epochs: no real frame seen; its own kitti64=reports/default/pretrained_real_dev/metrics.json,reports/default/pretrained_kitti64_eval/metrics.json" \
  --stage "not shipped: the same pre-training with a reflectance input channel instead of density (configs/default-reflectance.yaml): no real frame seen; the shipped kitti64=reports/candidate-glass-refl/pretrained_real_dev/metrics.json,reports/candidate-glass-refl/pretrained_kitti64_eval/metrics.json" \
  --stage "not shipped: the same pre-training with augmentation off (configs/default-noaug.yaml): no real frame seen; the shipped kitti64=reports/candidate-glass-noaug/pretrained_real_dev/metrics.json,reports/candidate-glass-noaug/pretrained_kitti64_eval/metrics.json" \
  --stage "not shipped: the shipped pre-training re-run from nothing on 2026-12-23 (same config, seed and world; today's code): no real frame seen; the shipped kitti64=reports/candidate-glass/rerun/pretrained_real_dev/metrics.json,reports/candidate-glass/rerun/pretrained_kitti64_eval/metrics.json" \
  --stage "+ the real fine-tune, mix 2.0, lr 0.0005 (shipped; real figure in-sample, see the out-of-fold section)=reports/default/real_dev_seen/metrics.json,reports/default/kitti64_eval/metrics.json" \
  --report "kitti64 held-out=reports/default/kitti64_eval/metrics.json" \
  --report "nuscenes32 (domain shift)=reports/default/nuscenes32_eval/metrics.json" \
  --report "real KITTI dev frames (seen in fine-tuning: in-sample)=reports/default/real_dev_seen/metrics.json" \
  --calibration-note "calibrators fitted on the out-of-fold samples of the 24 real dev frames (calidet adapt; score samples inside the camera image only, where real labels exist)" \
  --command "${SIM_CMD% }" \
  --command "calidet simulate --profile nuscenes32 --frames 2000 --seed 0 --out data/nuscenes32" \
  --command "calidet train --config configs/default.yaml --data data/kitti64 --out runs/default" \
  --command "calidet export --checkpoint runs/default/last.pt --out runs/pretrained --data data/kitti64 --recal-split recal --name pretrained" \
  --command "calidet adapt --init runs/default/last.pt --real ../shared/data/real/kitti --out runs/real --mix-data data/kitti64" \
  --command "calidet export --checkpoint runs/real/all/last.pt --out models/default --samples runs/real/oof_samples.npz --cross-fit runs/real/adapt.json --name default" \
  --command "calidet evaluate --bundle models/default --data data/kitti64 --split eval --out reports/default/kitti64_eval" \
  --command "calidet evaluate --bundle models/default --data data/nuscenes32 --split eval --limit 500 --out reports/default/nuscenes32_eval" \
  --command "calidet evaluate --bundle models/default --data ../shared/data/real/kitti --split dev --out reports/default/real_dev_seen" \
  --command "python benchmarks/real_refit.py --bundle runs/pretrained --both-halves --methods $M --out reports/default/real_refit_pretrained" \
  --command "python benchmarks/real_refit.py --unseen runs/real --methods $M --out reports/default/real_refit_unseen" \
  --command "# the pre-training rows marked not shipped, and the fine-tune ablations (not rebuilt by this script):" \
  --command "WORLD=data/kitti64-1f78af7 REPORT=reports/ablation-gtsample-pretrain bash scripts/pretrain_candidate.sh gtsample configs/default-gtsample.yaml  # data/kitti64-1f78af7: the world of the first command with --set parked_with_traffic=None --set glass_transmit=0 added" \
  --command "REPORT=reports/candidate-frontyards bash scripts/pretrain_candidate.sh frontyards -- --set parked_with_traffic=None --set glass_transmit=0" \
  --command "cp -r runs/default runs/candidate-glass && CONFIG=configs/finetune-real-noaug.yaml TAG=noaug WORLD=data/kitti64 bash scripts/adapt_candidate.sh glass" \
  --command "WORLD=data/kitti64 bash scripts/pretrain_candidate.sh glass-refl configs/default-reflectance.yaml && WORLD=data/kitti64 CONFIG=configs/finetune-real-reflectance.yaml bash scripts/adapt_candidate.sh glass-refl" \
  --command "calidet adapt --config configs/finetune-real-reflectance.yaml --init runs/candidate-glass-refl/last.pt --real ../shared/data/real/kitti --out runs/candidate-glass-refl-real-seed1 --mix-data data/kitti64 --folds-only --seed 1  # then cp its adapt.json to reports/candidate-glass-refl/seed1/" \
  --command "WORLD=data/kitti64 bash scripts/pretrain_candidate.sh glass-noaug configs/default-noaug.yaml && WORLD=data/kitti64 bash scripts/adapt_candidate.sh glass-noaug" \
  --command "calidet adapt --init runs/candidate-glass-noaug/last.pt --real ../shared/data/real/kitti --out runs/candidate-glass-noaug-real-seed1 --mix-data data/kitti64 --folds-only --seed 1  # then cp its adapt.json to reports/candidate-glass-noaug/seed1/" \
  --command "REPORT=reports/candidate-glass/rerun WORLD=data/kitti64 bash scripts/pretrain_candidate.sh glass configs/default.yaml && REPORT=reports/candidate-glass/rerun WORLD=data/kitti64 bash scripts/adapt_candidate.sh glass  # the shipped recipe re-run from nothing" \
  --command "# or all of it: bash scripts/make_default_model.sh" \
  --refit "the pre-trained checkpoint (no real frame seen), 12 frames fitted and 12 judged, both ways=reports/default/real_refit_pretrained/real_refit.json" \
  --refit "the fold models of calidet adapt, on the 12 frames each never saw: 6 fitted and 6 judged, both ways=reports/default/real_refit_unseen/real_refit.json" \
  --refit "the same for the shipped recipe re-run from nothing on 2026-12-23 (its own fold models; today's code, auto's folds order-invariant)=reports/candidate-glass/rerun/real_refit_unseen/real_refit.json" \
  --fine-tune-ablation "12aace8d's fine-tune on its pre-training (1f78af7's world; cross-fit by auto before 2026-12-14)=reports/ablation-gtsample-finetune/baseline_adapt.json" \
  --fine-tune-ablation "the same + ground-truth sampling (configs/finetune-real-gtsample.yaml; auto before 2026-12-14)=reports/ablation-gtsample-finetune/adapt.json" \
  --fine-tune-ablation "the shipped fine-tune on the shipped pre-training (+ headings and windows)=reports/default/adapt.json" \
  --fine-tune-ablation "the same with augmentation off (configs/finetune-real-noaug.yaml)=reports/candidate-glass/noaug/adapt.json" \
  --fine-tune-ablation "the same fine-tune on the reflectance-input pre-training (configs/finetune-real-reflectance.yaml)=reports/candidate-glass-refl/adapt.json" \
  --fine-tune-ablation "the same, seed 1 (calidet adapt --seed 1: one fine-tune's seed noise)=reports/candidate-glass-refl/seed1/adapt.json" \
  --fine-tune-ablation "the shipped fine-tune on the augmentation-off pre-training (configs/default-noaug.yaml)=reports/candidate-glass-noaug/adapt.json" \
  --fine-tune-ablation "the same, seed 1 (calidet adapt --seed 1)=reports/candidate-glass-noaug/seed1/adapt.json" \
  --fine-tune-ablation "the shipped recipe re-run from nothing on 2026-12-23: pre-training and fine-tune, same configs and seeds (its run-to-run noise)=reports/candidate-glass/rerun/adapt.json" \
  --note "${CARD_NOTE:-Pre-trained on the kitti64 world in data/kitti64, written by calidet simulate at commit $SIM_COMMIT, 3 + 10 epochs, the last two at a tenth of the rate, 2 torch threads. The epoch times include whatever else the machine ran meanwhile.}"

# 5. the int8 serving option: an int8 copy of models/default, output heads float, activation ranges and
# calibrators from data/kitti64 (so a world simulated at another commit gives another int8 copy: the card
# names it); scored beside the fp32 model with calibrators refitted the same way. Skipped when
# models/default-int8 is already the int8 copy of today's models/default and its reports exist.
if [ "$CARD_ONLY" = 1 ]; then
  echo "CARD_ONLY=1: models/default/README.md written, step 5 skipped"
  exit 0
fi
FP_SHA=$($PY -c "from detector.bundle import load_bundle; print(load_bundle('models/default').onnx_sha256)")
Q=reports/default-int8-${FP_SHA:0:8}
FROM_SHA=$($PY -c "import json; print(json.load(open('models/default-int8/manifest.json'))['quantization']['from_onnx_sha256'])" 2>/dev/null || true)
if [ "$FROM_SHA" = "$FP_SHA" ] && [ -f "$Q/int8_float_heads_k64/metrics.json" ] && [ -f "$Q/fp32_simcal_k64/metrics.json" ]; then
  echo "models/default-int8 is the int8 copy of models/default (${FP_SHA:0:8}): step 5 skipped"
  exit 0
fi
$CAL quantize --bundle models/default --out models/default-int8 --data data/kitti64
$CAL evaluate --bundle models/default-int8 --data "$REAL" --split dev --out "$Q/int8_float_heads_real"
$CAL evaluate --bundle models/default-int8 --data data/kitti64 --split eval --out "$Q/int8_float_heads_k64"
rm -rf /tmp/calidet-fp32-simcal && cp -r models/default /tmp/calidet-fp32-simcal
$PY -c "
from calibrators import CalibratorSet
from detector.bundle import load_bundle
from evaluation.evaluate import collect
b = load_bundle('/tmp/calidet-fp32-simcal')
s = collect(b, 'data/kitti64', 'recal', progress=False)['samples']
CalibratorSet('auto').fit(s, model_sha256=b.onnx_sha256).save(b.calibrators_path)"
$CAL evaluate --bundle /tmp/calidet-fp32-simcal --data "$REAL" --split dev --out "$Q/fp32_simcal_real"
$CAL evaluate --bundle /tmp/calidet-fp32-simcal --data data/kitti64 --split eval --out "$Q/fp32_simcal_k64"
rm -rf "$Q"/*/results "$Q"/*/samples.npz "$Q"/*/*.png  # keep metrics.json only, as the other int8 reports do
$CAL modelcard --bundle models/default-int8 \
  --report "kitti64 held-out=$Q/int8_float_heads_k64/metrics.json" \
  --report "real KITTI dev frames (the fp32 model saw them in fine-tuning: in-sample)=$Q/int8_float_heads_real/metrics.json" \
  --report "for comparison: the fp32 default with calibrators refitted the same way, kitti64 held-out=$Q/fp32_simcal_k64/metrics.json" \
  --report "for comparison: the fp32 default with calibrators refitted the same way, real dev frames=$Q/fp32_simcal_real/metrics.json" \
  --calibration-note "calibrators refitted on the kitti64 recal split through the model scored here (calidet quantize's fit, method auto): simulated frames only, where the fp32 default's shipped ones were fitted on out-of-fold samples of the real dev frames; refit on your own frames over /v1/recalibrate" \
  --command "calidet quantize --bundle models/default --out models/default-int8 --data data/kitti64" \
  --command "calidet evaluate --bundle models/default-int8 --data ../shared/data/real/kitti --split dev --out $Q/int8_float_heads_real" \
  --command "calidet evaluate --bundle models/default-int8 --data data/kitti64 --split eval --out $Q/int8_float_heads_k64" \
  --command "python benchmarks/bench_int8.py --int8 models/default-int8 --requests 60" \
  --command "# or all of it: bash scripts/make_default_model.sh (step 5)" \
  --note "The int8 copy of models/default: static QDQ quantisation, int8 per-channel weights, uint8 activations with ranges from 32 kitti64 train frames; the output heads (the score, box and log-variance convolutions) stay float32, since quantised the channels of each head would share one uint8 range. No training of its own: the training history below is the fp32 model's." \
  --note "Activation ranges, the refitted calibrators and the kitti64 figures come from the kitti64 world in data/kitti64, written by calidet simulate at commit $SIM_COMMIT." \
  --note "${INT8_NOTE:-Latency: see BENCHMARKS.md (python benchmarks/bench_int8.py).}"
