#!/usr/bin/env bash
# clearance_finetune.sh's run D (RUN=clearance_big: 1,024 envs, --actor-start-lr 1e-5,
# --reward-scale 0.02) continued from its last checkpoint, leg after leg. D was the first fine-tune
# of the shipped actor whose PPO learning rate left the schedule's 1e-5 floor (to ~2.5e-4) and whose
# training return improved, when its 30 minutes ran out (policy/pretrained/README.md).
#
#   scripts/clearance_continue.sh OUT_DIR [STEP...]     steps: train select data heldout curve (default: all)
#
# CHAIN (default "clearance_big clearance_big2") names D and its continuations in order, each under
# OUT_DIR/runs; the last is the one to train. SEED (default 14) is its seed; the 2026-12-25 legs were
# clearance_big2 (seed 14, MINUTES=25) and clearance_big3 (CHAIN="clearance_big clearance_big2
# clearance_big3" SEED=15 MINUTES=55).
#   - train: `train-policy --resume` the chain's second-to-last run's final.pt (its actor, critic and
#     Adam state), the same weights, envs and reward scale, --actor-start-lr 2.5e-4 (where D's
#     schedule was, and stayed), MINUTES (default 25) more, into the chain's last run (env steps count
#     from 0 there: add the earlier legs');
#   - select: every save interval's actor of every run of the chain, with the shipped actor as the
#     curve's first row, on the selection states against damping mode; the rule fixed before the
#     run, scripts/pick_actor.py --illegal-gate --only-if-better over them all;
#   - data: a new held-out dataset, seed 20261225 (2,048 episodes; first generated 2026-12-25 for
#     this chain), and its first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states;
#   - curve: every third save interval's actor of each run of the chain (and its last), with the
#     shipped actor first, on those held-out states against damping mode: the held-out learning
#     curve, reported after the select step, nothing chosen on it.
DEFAULT_STEPS="train select data heldout curve"
. "$(dirname "$0")/finetune_steps.sh" "$@"
read -r -a CHAIN <<< "${CHAIN:-clearance_big clearance_big2}"
(( ${#CHAIN[@]} >= 2 )) || { echo "CHAIN needs D and at least one continuation" >&2; exit 2; }
PICK="$OUT/pick_clearance_big.onnx"

if has train; then
  "$FD" train-policy --out "$OUT/runs/${CHAIN[-1]}" --stage 2 --init "$OUT/init_fit" \
    --resume "$OUT/runs/${CHAIN[-2]}/final.pt" --envs 1024 --workers 2 --iterations 5000 \
    --max-minutes "${MINUTES:-25}" --seed "${SEED:-14}" --entropy-coef 0 --reward-scale 0.02 --actor-start-lr 2.5e-4 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3 \
    --reward-weight protected_touch=-1 --reward-weight protected_clearance=-1
fi
if has select; then
  EVERY=${EVERY:-1} select_pick "${CHAIN[*]}" "$OUT/curve_select_clearance_big" "$PICK" --illegal-gate --only-if-better
fi
if has data; then
  heldout_data heldout7 20261225
fi
if has heldout; then
  heldout_eval heldout7 "$PICK"
fi
if has curve; then
  "$PY" scripts/policy_curve.py "$OUT/init_heldout7_first" "$OUT/runs/shipped" "${CHAIN[@]/#/$OUT/runs/}" \
    --out "$OUT/curve_heldout7_clearance_big" --every 3
fi
