#!/usr/bin/env bash
# The shipped actor fine-tuned with r_protected_touch on (policy/rewards.py): a penalty per
# protected part (head, hands) in contact during a control step, whatever the force. Why:
# eval-damage's N_illegal counts any touch, while the paper's r_contact only sees force beyond
# the part's own weight m_i g (the head, a geom of the 7.8 kg torso link, gets the torso's 77 N),
# and every fine-tune since the shipped actor's left N_illegal at 23-47% on the selection states.
# With it, the less-noise lever of std_finetune.sh (action std 0.5), which had cut f_contact and
# tau but raised N_illegal, and a critic warm-up: std_finetune.sh's N_illegal rose 23% -> 47% in
# its first 4 M steps while its fresh critic learned, so here the first WARMUP iterations
# (default 50, 256 k env steps) train the critic alone. falldata's levers; the paper gives none.
#
#   scripts/touch_finetune.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
# OUT_DIR needs predictor/, init_fit/, init_select/ (tau_finetune.sh's data step, without its
# seed-20261218 held-out set).
#   - train: `train-policy --init-actor` the shipped actor (a fresh critic), std STD (default
#     0.5), critic warm-up WARMUP iterations, the tau recipe's weights, protected_touch=TOUCH
#     (default -1), no entropy bonus, seed 10, 128 envs on 2 workers, MINUTES (default 55);
#   - select: every third save interval's actor (and the last) of runs/touch, with the shipped
#     actor as the curve's first row, on the selection states against damping mode; the rule,
#     fixed before the run, is tau_continue.sh's: scripts/pick_actor.py --illegal-gate --only-if-better;
#   - data: a new held-out dataset, seed 20261223 (2,048 episodes, never generated before), and
#     its first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"
STD=${STD:-0.5}
TOUCH=${TOUCH:--1}
WARMUP=${WARMUP:-50}

if has train; then
  "$FD" train-policy --out "$OUT/runs/touch" --stage 2 --init "$OUT/init_fit" --init-actor "$SHIPPED" \
    --init-std "$STD" --critic-warmup "$WARMUP" --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-55}" \
    --seed 10 --entropy-coef 0 --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3 \
    --reward-weight protected_touch="$TOUCH"
fi
gated_steps touch "$OUT/curve_select_touch" "$OUT/pick_touch.onnx" heldout5 20261223
