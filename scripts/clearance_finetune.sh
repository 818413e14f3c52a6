#!/usr/bin/env bash
# The shipped actor fine-tuned with a dense floor-clearance penalty on the protected parts
# (r_protected_clearance, policy/rewards.py: per head or hand, 0 at 10 cm from the floor, 1 on it).
# Why: r_contact and r_protected_touch only speak once a hand or the head has touched, and the
# touch fine-tune's illegal contacts stayed at 23-25% of the selection states; most of them are real
# strikes (touch_finetune.sh's diagnosis), so the penalty for them was already large. A term that
# grows while the part comes down tells PPO which motion keeps it off before the strike. On the
# shipped actor's own rollouts (64 selection states, measured before the run), episodes with an
# illegal contact averaged 0.61 of it per control step, clean ones 0.32. Everything else is
# touch_finetune.sh's recipe (std 0.5, critic warm-up, the tau weights, protected_touch -1, no
# entropy bonus). falldata's lever; the paper gives none.
#
#   scripts/clearance_finetune.sh OUT_DIR [STEP...]     steps: train select data heldout (default: all)
#
# OUT_DIR needs predictor/, init_fit/, init_select/ (tau_finetune.sh's data step, without its
# seed-20261218 held-out set).
#   - train: `train-policy --init-actor` the shipped actor (a fresh critic), --reward-weight
#     protected_clearance=WEIGHT (default -1), seed SEED (default 13), 128 envs on 2 workers,
#     MINUTES (default 45), into OUT_DIR/runs/RUN (default clearance); ACTOR_LR, if set, is
#     --actor-start-lr (the learning rate when the actor first trains, after the warm-up), and
#     REWARD_SCALE, if set, --reward-scale (the factor on the step reward PPO sees); ENVS (default
#     128) and WARMUP (critic warm-up iterations, default 50) for larger PPO batches; ITERATIONS
#     (default 5000, the warm-up's included) to stop at an iteration count rather than MINUTES.
#     WEIGHT=0 is the ablation without the term (and without the floor-gap sensors): run D's
#     settings without it, RUN=noclear_big WEIGHT=0 ENVS=1024 WARMUP=6 ACTOR_LR=1e-5
#     REWARD_SCALE=0.02 ITERATIONS=156 MINUTES=40, the same 156 iterations as D;
#   - select: tau_continue.sh's rule, fixed before the run (scripts/pick_actor.py --illegal-gate
#     --only-if-better), on the selection states;
#   - data: a new held-out dataset, seed 20261225 (2,048 episodes; noise_finetune.sh had reserved it
#     and picked nothing; since 2026-12-25 it reports clearance_continue.sh's pick), and its
#     first-alarm states under the same predictor;
#   - heldout: damping, the shipped actor and the pick on those states.
DEFAULT_STEPS="train select data heldout"
. "$(dirname "$0")/finetune_steps.sh" "$@"
RUN=${RUN:-clearance}
EXTRA_FLAGS=()
[[ -n "${ACTOR_LR:-}" ]] && EXTRA_FLAGS+=(--actor-start-lr "$ACTOR_LR")
[[ -n "${REWARD_SCALE:-}" ]] && EXTRA_FLAGS+=(--reward-scale "$REWARD_SCALE")

if has train; then
  "$FD" train-policy --out "$OUT/runs/$RUN" --stage 2 --init "$OUT/init_fit" --init-actor "$SHIPPED" \
    --init-std 0.5 --critic-warmup "${WARMUP:-50}" --envs "${ENVS:-128}" --workers 2 --iterations "${ITERATIONS:-5000}" \
    --max-minutes "${MINUTES:-45}" --seed "${SEED:-13}" --entropy-coef 0 --reward-weight torque=-0.5 --reward-weight joint=-0.25 \
    --reward-weight peak_torque=-3 --reward-weight protected_touch=-1 --reward-weight protected_clearance="${WEIGHT:--1}" "${EXTRA_FLAGS[@]}"
fi
gated_steps "$RUN" "$OUT/curve_select_$RUN" "$OUT/pick_$RUN.onnx" heldout7 20261225
