#!/usr/bin/env bash
# The tau fine-tune continued (scripts/tau_finetune.sh's run, from its last checkpoint), chosen
# by a rule that also gates N_illegal, and reported on held-out states nobody looked at.
#
#   scripts/tau_continue.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
# OUT_DIR is tau_finetune.sh's (it needs runs/ft/final.pt, predictor/, init_fit/, init_select/).
#   - train: `train-policy --resume runs/ft/final.pt`, the same reward weights, entropy 0 and
#     envs, seed 6, MINUTES (default 45) more; env steps in runs/ft2 count from 0 (add the first
#     run's 3,456,000).
#   - select: every third save interval's actor (and the last) of runs/ft2, with the shipped
#     actor as the curve's first row, on the selection states against damping mode; the rule,
#     fixed before any of these actors was evaluated: scripts/pick_actor.py --illegal-gate
#     --only-if-better (the lowest tau/tau_d + f_contact/f_contact_d among actors with N_illegal
#     <= 10%, else among those with N_illegal no higher than the shipped actor's; kept only if it
#     also scores below the shipped actor).
#   - data: a new held-out dataset, seed 20261220 (2,048 episodes, never generated before), and
#     its first-alarm states under the same predictor.
#   - heldout: damping, the pick and the shipped actor on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"

if has train; then
  "$FD" train-policy --out "$OUT/runs/ft2" --stage 2 --init "$OUT/init_fit" --resume "$OUT/runs/ft/final.pt" \
    --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-45}" --seed 6 --entropy-coef 0 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
gated_steps ft2 "$OUT/curve_select2" "$OUT/pick2.onnx" heldout2 20261220
