#!/usr/bin/env bash
# std_finetune.sh's run continued from its last checkpoint (the action std it reached, ~0.5,
# and its critic) with the contact term's weight 3x (w_c -0.1 -> -0.3): on the selection
# states that run lowered f_contact from -21.8% to -26.3% of damping mode and tau below damping
# mode, but its illegal contacts rose from 23% to 39% of trials, so nothing passed the rule's
# N_illegal gate. w_c scales the paper's r_contact, whose w_s = 1000 on head and hands is what
# keeps them off the ground; falldata's weight choice, not the paper's (which gives none).
#
#   scripts/std_continue.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
# OUT_DIR is std_finetune.sh's (it needs runs/std/final.pt, predictor/, init_fit/, init_select/).
#   - train: `train-policy --resume runs/std/final.pt`, seed 9, the tau recipe's other weights,
#     entropy 0, 128 envs on 2 workers, MINUTES (default 50); env steps in runs/std2 count from
#     0 (add the first run's 7,424,000);
#   - select: every third save interval's actor (and the last) of runs/std2, with the shipped
#     actor as the curve's first row, on the selection states against damping mode; the rule,
#     fixed before any of these actors was evaluated, is tau_continue.sh's:
#     scripts/pick_actor.py --illegal-gate --only-if-better;
#   - data: a new held-out dataset, seed 20261222 (2,048 episodes, never generated before), and
#     its first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"

if has train; then
  "$FD" train-policy --out "$OUT/runs/std2" --stage 2 --init "$OUT/init_fit" --resume "$OUT/runs/std/final.pt" \
    --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-50}" --seed 9 --entropy-coef 0 \
    --reward-weight contact=-0.3 --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
gated_steps std2 "$OUT/curve_select_std2" "$OUT/pick_std2.onnx" heldout4 20261222
