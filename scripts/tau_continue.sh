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
set -euo pipefail
OUT=${1:?usage: scripts/tau_continue.sh OUT_DIR [train] [select] [data] [heldout]}
shift
STEPS=${*:-train select data heldout}
FD=${FALLDATA:-.venv/bin/falldata}
PY=${PYTHON:-.venv/bin/python}
# The incumbent: the policy shipped when the script ran. To reproduce the runs of 2026-12-16/17,
# give the one before them: git show 9a17fda:policy/pretrained/policy.onnx > prev.onnx; SHIPPED=prev.onnx
SHIPPED=${SHIPPED:-policy/pretrained/policy.onnx}
has() { [[ " $STEPS " == *" $1 "* ]]; }

if has train; then
  "$FD" train-policy --out "$OUT/runs/ft2" --stage 2 --init "$OUT/init_fit" --resume "$OUT/runs/ft/final.pt" \
    --envs 128 --workers 2 --iterations 5000 --max-minutes "${MINUTES:-45}" --seed 6 --entropy-coef 0 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
if has select; then
  mkdir -p "$OUT/runs/shipped/curve"
  cp "$SHIPPED" "$OUT/runs/shipped/curve/policy_0000000000.onnx"
  "$PY" scripts/policy_curve.py "$OUT/init_select" "$OUT/runs/shipped" "$OUT/runs/ft2" --out "$OUT/curve_select2" --every 3
  "$PY" scripts/pick_actor.py "$OUT/curve_select2/curve.csv" --runs ft2 --out "$OUT/pick2.onnx" --illegal-gate \
    --only-if-better
fi
if has data; then
  "$FD" generate "$OUT/heldout2_ds" --episodes 2048 --seed 20261220
  "$FD" sample-init "$OUT/heldout2_ds" --predictor "$OUT/predictor" --first-alarm --out "$OUT/init_heldout2_first"
fi
if has heldout; then
  controllers=(--controller damping --controller "$SHIPPED")
  [[ -f "$OUT/pick2.onnx" ]] && controllers+=(--controller "$OUT/pick2.onnx")
  "$FD" eval-damage "$OUT/init_heldout2_first" "${controllers[@]}" --out "$OUT/heldout2_first"
fi
