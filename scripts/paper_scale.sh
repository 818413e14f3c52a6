#!/usr/bin/env bash
# The paper-scale study of README "Paper scale": 81,920 lean trajectories, then the fall
# predictor on the paper's 65,536 / 16,384 split, at t2 = T-0.1 s and T-0.2 s, with the
# paper's defaults and the tuned recipe.
#
#   scripts/paper_scale.sh OUT_DIR [STEP...]   steps: generate label train eval heldout ablate (default: all)
#
# Every step can be run again: `generate` resumes after the last complete shard (interrupt it
# whenever), `label` rewrites its label sets, a training run rewrites its run directory.
# On 2 cores: generate ~1-1.3 h, each training run 5-10 min, the ablation (7 runs) ~45 min.
# `heldout` generates 4,096 episodes with a seed never used in development (20261217) and
# evaluates the tuned T-0.1 run there, at 0.5 and at its training-split-calibrated threshold.
set -euo pipefail
OUT=${1:?usage: scripts/paper_scale.sh OUT_DIR [generate] [label] [train] [eval] [heldout] [ablate]}
shift
STEPS=${*:-generate label train eval heldout ablate}
FD=${FALLDATA:-.venv/bin/falldata}
DS=$OUT/dataset
# The tuned recipe: the 4,096-episode study's (batch 256 x 20 epochs, ~250 optimizer steps)
# scaled to 20x the data: batches of 1024, 10 epochs (~640 steps), cosine learning rate.
TUNED=(--batch-size 1024 --epochs 10 --lr-schedule cosine)

has() { [[ " $STEPS " == *" $1 "* ]]; }

if has generate; then
  "$FD" generate "$DS" --episodes 81920 --record lean
  "$FD" validate "$DS"
  du -sb "$DS" "$DS/data"
fi
if has label; then
  "$FD" label "$DS"                                  # t1 = max(2T/3, onset), t2 = T-0.1 s
  "$FD" label "$DS" --t2 T-0.2 --name t2_0.2
fi
for labels in default t2_0.2; do
  if has train; then
    "$FD" train-predictor "$DS" --labels "$labels" --out "$OUT/paper_$labels"   # 4096 x 5 epochs
    "$FD" train-predictor "$DS" --labels "$labels" --out "$OUT/tuned_$labels" "${TUNED[@]}"
  fi
  if has eval; then
    for run in paper tuned; do
      "$FD" eval-predictor "$OUT/${run}_$labels" "$DS"                          # validation split
    done
    # The paper's FAR of that row (0.04% at T-0.1 s, 0.06% at T-0.2 s), with the threshold
    # chosen on the training split.
    far=$([[ $labels == default ]] && echo 0.04 || echo 0.06)
    "$FD" eval-predictor "$OUT/tuned_$labels" "$DS" --target-far "$far" --out "$OUT/tuned_$labels/eval_far$far"
  fi
done
if has heldout; then
  FRESH=$OUT/fresh_20261217
  "$FD" generate "$FRESH" --episodes 4096 --seed 20261217 --record lean
  "$FD" label "$FRESH"
  threshold=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['threshold'])" \
              "$OUT/tuned_default/eval_far0.04/metrics.json")
  "$FD" eval-predictor "$OUT/tuned_default" "$FRESH" --split all --out "$OUT/heldout/tuned_default"
  "$FD" eval-predictor "$OUT/tuned_default" "$FRESH" --split all --threshold "$threshold" \
      --out "$OUT/heldout/tuned_default_far0.04"
fi
if has ablate; then
  # The paper's seven rows, each with the paper's defaults (4096 x 5 epochs); its masked GRU
  # T-0.1 / T-0.2 rows are the same runs as paper_default / paper_t2_0.2.
  "$FD" ablate-predictor "$DS" --out "$OUT/ablation"
fi
