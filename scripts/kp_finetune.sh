#!/usr/bin/env bash
# The shipped actor fine-tuned with softer legs and waist while it protects: `train-policy
# --init-actor` (a fresh critic) with the leg and waist stiffness kp at KP x the nominal
# walking policy's (default 0.5; `--leg-waist-kp-scale`, falldata's lever: the paper does not
# give its policy's gains), the tau recipe's reward weights and no entropy bonus.
#
#   scripts/kp_finetune.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
# OUT_DIR is tau_finetune.sh's (it needs predictor/, init_fit/, init_select/).
#   - train: seed 7, 128 envs on 2 workers, MINUTES (default 60);
#   - select: every third save interval's actor (and the last) of runs/kp, with the shipped
#     actor as the curve's first row, on the selection states against damping mode; the rule,
#     fixed before any of these actors was evaluated, is tau_continue.sh's:
#     scripts/pick_actor.py --illegal-gate --only-if-better;
#   - data: a new held-out dataset, seed 20261221 (2,048 episodes, never generated before), and
#     its first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"
KP=${KP:-0.5}

if has train; then
  "$FD" train-policy --out "$OUT/runs/kp" --stage 2 --init "$OUT/init_fit" --init-actor "$SHIPPED" \
    --leg-waist-kp-scale "$KP" --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-60}" \
    --seed 7 --entropy-coef 0 --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
gated_steps kp "$OUT/curve_select_kp" "$OUT/pick_kp.onnx" heldout3 20261221
