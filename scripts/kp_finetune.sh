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
set -euo pipefail
OUT=${1:?usage: scripts/kp_finetune.sh OUT_DIR [train] [select] [data] [heldout]}
shift
STEPS=${*:-train select data heldout}
FD=${FALLDATA:-.venv/bin/falldata}
PY=${PYTHON:-.venv/bin/python}
SHIPPED=${SHIPPED:-policy/pretrained/policy.onnx}     # the incumbent: the policy shipped when the script ran
KP=${KP:-0.5}
has() { [[ " $STEPS " == *" $1 "* ]]; }

if has train; then
  "$FD" train-policy --out "$OUT/runs/kp" --stage 2 --init "$OUT/init_fit" --init-actor "$SHIPPED" \
    --leg-waist-kp-scale "$KP" --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-60}" \
    --seed 7 --entropy-coef 0 --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
if has select; then
  mkdir -p "$OUT/runs/shipped/curve"
  cp "$SHIPPED" "$OUT/runs/shipped/curve/policy_0000000000.onnx"
  "$PY" scripts/policy_curve.py "$OUT/init_select" "$OUT/runs/shipped" "$OUT/runs/kp" --out "$OUT/curve_select_kp" --every 3
  "$PY" scripts/pick_actor.py "$OUT/curve_select_kp/curve.csv" --runs kp --out "$OUT/pick_kp.onnx" --illegal-gate \
    --only-if-better
fi
if has data; then
  "$FD" generate "$OUT/heldout3_ds" --episodes 2048 --seed 20261221
  "$FD" sample-init "$OUT/heldout3_ds" --predictor "$OUT/predictor" --first-alarm --out "$OUT/init_heldout3_first"
fi
if has heldout; then
  controllers=(--controller damping --controller "$SHIPPED")
  [[ -f "$OUT/pick_kp.onnx" ]] && controllers+=(--controller "$OUT/pick_kp.onnx")
  "$FD" eval-damage "$OUT/init_heldout3_first" "${controllers[@]}" --out "$OUT/heldout3_first"
fi
