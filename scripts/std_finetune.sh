#!/usr/bin/env bash
# The shipped actor fine-tuned with less action noise: `train-policy --init-actor` (a fresh
# critic) with the Gaussian action std started at STD (default 0.5 action units, 0.125 rad of
# PD target) instead of 1.0, the tau recipe's reward weights and no entropy bonus.
# Why: the shipped actor's fine-tunes ended at std 1.7-1.8 (0.43 rad of PD target per joint and
# control step), so PPO optimised the noisy behaviour while eval-damage runs the mean action.
# falldata's lever; the paper does not give its policy's noise.
#
#   scripts/std_finetune.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
# OUT_DIR is tau_finetune.sh's (it needs predictor/, init_fit/, init_select/).
#   - train: seed 8, 128 envs on 2 workers, MINUTES (default 60);
#   - select: every third save interval's actor (and the last) of runs/std, with the shipped
#     actor as the curve's first row, on the selection states against damping mode; the rule,
#     fixed before any of these actors was evaluated, is tau_continue.sh's:
#     scripts/pick_actor.py --illegal-gate --only-if-better;
#   - data: a new held-out dataset, seed 20261222 (2,048 episodes, never generated before), and
#     its first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"
STD=${STD:-0.5}

if has train; then
  "$FD" train-policy --out "$OUT/runs/std" --stage 2 --init "$OUT/init_fit" --init-actor "$SHIPPED" \
    --init-std "$STD" --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-60}" \
    --seed 8 --entropy-coef 0 --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
gated_steps std "$OUT/curve_select_std" "$OUT/pick_std.onnx" heldout4 20261222
