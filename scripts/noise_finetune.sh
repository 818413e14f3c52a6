#!/usr/bin/env bash
# The shipped actor fine-tuned with temporally correlated action noise (policy/exploration.py):
# each env's exploration noise is AR(1) in time (correlation RHO per control step, default 0.95,
# restarted each episode), so that a perturbed posture is held for a good part of the 0.8 s fall
# instead of averaging out through the PD loop. Why: the open-loop postures of
# scripts/posture_oracle.py, held from the switch on, land far softer than the policy, and those
# picks survive a velocity jitter of the states (README, "How much softer can these falls be?").
# Everything else is touch_finetune.sh's recipe (std 0.5, critic warm-up, the tau weights,
# protected_touch -1, no entropy bonus). falldata's lever; the paper gives none.
#
#   scripts/noise_finetune.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
# OUT_DIR needs predictor/, init_fit/, init_select/ (tau_finetune.sh's data step, without its
# seed-20261218 held-out set).
#   - train: `train-policy --init-actor` the shipped actor (a fresh critic), --noise-correlation
#     RHO, --init-std STD (default 0.5), seed SEED (default 11), 128 envs on 2 workers, MINUTES
#     (default 55), into OUT_DIR/runs/RUN (default noise);
#   - select: tau_continue.sh's rule, fixed before the run (scripts/pick_actor.py --illegal-gate
#     --only-if-better), on the selection states;
#   - data: a new held-out dataset, seed 20261225 (2,048 episodes, never generated before), and
#     its first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"
RHO=${RHO:-0.95}
STD=${STD:-0.5}
RUN=${RUN:-noise}

if has train; then
  "$FD" train-policy --out "$OUT/runs/$RUN" --stage 2 --init "$OUT/init_fit" --init-actor "$SHIPPED" \
    --init-std "$STD" --critic-warmup 50 --noise-correlation "$RHO" --envs 128 --workers 2 --iterations 5000 \
    --max-minutes "${MINUTES:-55}" --seed "${SEED:-11}" --entropy-coef 0 --reward-weight torque=-0.5 --reward-weight joint=-0.25 \
    --reward-weight peak_torque=-3 --reward-weight protected_touch=-1
fi
gated_steps "$RUN" "$OUT/curve_select_$RUN" "$OUT/pick_$RUN.onnx" heldout6 20261225
