#!/usr/bin/env bash
# clearance_finetune.sh's run D (RUN=clearance_big: 1,024 envs, --actor-start-lr 1e-5,
# --reward-scale 0.02) continued from its last checkpoint. D was the first fine-tune of the shipped
# actor whose PPO learning rate left the schedule's 1e-5 floor (to ~2.5e-4) and whose training return
# improved, when its 30 minutes ran out (policy/pretrained/README.md).
#
#   scripts/clearance_continue.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
#   - train: `train-policy --resume runs/clearance_big/final.pt` (its actor, critic and Adam state),
#     the same weights, envs and reward scale, --actor-start-lr 2.5e-4 (where D's schedule was),
#     seed 14, MINUTES (default 25) more, into runs/clearance_big2 (env steps count from 0 there:
#     add D's);
#   - select: every save interval's actor of D and of this run, with the shipped actor as the curve's
#     first row, on the selection states against damping mode; the rule fixed before the run,
#     scripts/pick_actor.py --illegal-gate --only-if-better over both runs;
#   - data: a new held-out dataset, seed 20261225 (2,048 episodes, never generated before), and its
#     first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"
PICK="$OUT/pick_clearance_big.onnx"

if has train; then
  "$FD" train-policy --out "$OUT/runs/clearance_big2" --stage 2 --init "$OUT/init_fit" \
    --resume "$OUT/runs/clearance_big/final.pt" --envs 1024 --workers 2 --iterations 5000 \
    --max-minutes "${MINUTES:-25}" --seed 14 --entropy-coef 0 --reward-scale 0.02 --actor-start-lr 2.5e-4 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3 \
    --reward-weight protected_touch=-1 --reward-weight protected_clearance=-1
fi
if has select; then
  EVERY=1 select_pick "clearance_big clearance_big2" "$OUT/curve_select_clearance_big" "$PICK" \
    --illegal-gate --only-if-better
fi
if has data; then
  heldout_data heldout7 20261225
fi
if has heldout; then
  heldout_eval heldout7 "$PICK"
fi
