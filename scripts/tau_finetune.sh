#!/usr/bin/env bash
# The tau fine-tune: the shipped actor (policy/pretrained/policy.onnx) trained on with
# r_peak_torque on and no entropy bonus (the recipe the lost t3/t4 runs pointed to,
# policy/pretrained/README.md), from `train-policy --init-actor` (a fresh critic).
#
#   scripts/tau_finetune.sh OUT_DIR [STEP...]     steps: data train select heldout (default: all)
#
# Its states come from a predictor trained on the seed-0 training dataset itself (the
# paper-scale predictor of scripts/protective_policy.sh was lost with a machine restart), so
# its first-alarm states are not the README's; the shipped actor is evaluated again on them.
#   - seed 0, 8,192 episodes: the predictor's data (tuned recipe, calibrated to FAR 0.04% on its
#     training split), and its first-alarm states split 80/20 by episode into the training
#     states and the selection states;
#   - seed 20261218, 2,048 episodes: the held-out first-alarm states of the reported table.
# The rule, fixed before any fine-tuned actor was evaluated: on the selection states, every
# third save interval's actor (and the last) against damping mode; the lowest
# tau/tau_damping + f_contact/f_contact_damping among actors with N_illegal <= 10%, else among
# all; it counts as better than the shipped actor only if it also scores below it there.
# On 2 cores: data ~10 min, label + predictor ~4 min, init states ~4 min, train MINUTES
# (default 32), select ~3 min, heldout ~1 min.
DEFAULT_STEPS="data train select heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"

if has data; then
  "$FD" generate "$OUT/train_ds" --episodes 8192 --seed 0
  "$FD" generate "$OUT/heldout_ds" --episodes 2048 --seed 20261218
  "$FD" label "$OUT/train_ds"
  "$FD" label "$OUT/heldout_ds"
  "$FD" train-predictor "$OUT/train_ds" --out "$OUT/predictor" --batch-size 256 --epochs 20 --lr-schedule cosine
  "$FD" eval-predictor "$OUT/predictor" "$OUT/train_ds" --target-far 0.04
  "$FD" sample-init "$OUT/train_ds" --predictor "$OUT/predictor" --first-alarm --out "$OUT/init_train_first"
  "$FD" split-init "$OUT/init_train_first" --train "$OUT/init_fit" --select "$OUT/init_select"
  "$FD" sample-init "$OUT/heldout_ds" --predictor "$OUT/predictor" --first-alarm --out "$OUT/init_heldout_first"
fi
if has train; then
  "$FD" train-policy --out "$OUT/runs/ft" --stage 2 --init "$OUT/init_fit" --init-actor "$SHIPPED" \
    --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-32}" --seed 5 --entropy-coef 0 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
if has select; then
  select_pick ft "$OUT/curve_select" "$OUT/pick.onnx"
fi
if has heldout; then
  "$FD" eval-damage "$OUT/init_heldout_first" --controller damping --controller "$OUT/pick.onnx" \
    --controller "$SHIPPED" --out "$OUT/heldout_first"
fi
