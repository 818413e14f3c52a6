#!/usr/bin/env bash
# The protective-policy study of README "Protective policy: the held-out protocol": data,
# Stage I -> Stage II training, the learning curve, the held-out tables and RQ3 (FastSAC).
#
#   PREDICTOR=RUN [THRESHOLD=P] scripts/protective_policy.sh OUT_DIR [STEP...]
#   steps: data stage1 stage2 stage2more curve heldout rq3 (default: all); stage2tau curvetau
#   (the peak_torque attempt, run after the others: see below)
#
# PREDICTOR is a fall-predictor run (train-predictor) of the PPO walking policy's data; the
# README's is the paper-scale tuned T-0.1 run at its training-split-calibrated threshold
# (THRESHOLD=0.593784749507904, FAR 0.037%). Seeds:
#   - seed 0: the training dataset (8,192 episodes: the paper-scale dataset's first 8,192).
#     Its first-alarm states are split by episode 80/20 into the states the policy trains
#     on and the selection states that choose checkpoints and settings.
#   - seed 20261218: the held-out dataset (2,048 episodes) that the reported tables come from.
#     Nothing was chosen on it.
#   - seed 20261219: the FastSAC dataset of RQ3 (2,048 episodes), with its own predictor.
# On 2 cores: data ~13 min, stage1 16 min, stage2 STAGE2_MINUTES (default 65), stage2more
# (Stage II resumed from stage2's last checkpoint, seed 2) 19 min, curve ~6 min (it also picks
# the checkpoint: OUT/chosen.onnx), heldout ~8 min, rq3 ~6 min.
set -euo pipefail
OUT=${1:?usage: PREDICTOR=RUN scripts/protective_policy.sh OUT_DIR [data] [stage1] [stage2] [stage2more] [curve] [heldout] [rq3]}
shift
STEPS=${*:-data stage1 stage2 stage2more curve heldout rq3}
FD=${FALLDATA:-.venv/bin/falldata}
PY=${PYTHON:-.venv/bin/python}
ENVS=${ENVS:-128}
THRESHOLD_ARGS=()
[[ -n "${THRESHOLD:-}" ]] && THRESHOLD_ARGS=(--threshold "$THRESHOLD")

has() { [[ " $STEPS " == *" $1 "* ]]; }
need_predictor() { : "${PREDICTOR:?set PREDICTOR=RUN_DIR (a predictor of the PPO walking policy data)}"; }

if has data; then
  need_predictor
  "$FD" generate "$OUT/train_ds" --episodes 8192 --seed 0
  "$FD" generate "$OUT/heldout_ds" --episodes 2048 --seed 20261218
  "$FD" sample-init "$OUT/train_ds" --predictor "$PREDICTOR" "${THRESHOLD_ARGS[@]}" --first-alarm --out "$OUT/init_train_first"
  "$FD" split-init "$OUT/init_train_first" --train "$OUT/init_fit" --select "$OUT/init_select"
  "$FD" sample-init "$OUT/heldout_ds" --predictor "$PREDICTOR" "${THRESHOLD_ARGS[@]}" --first-alarm --out "$OUT/init_heldout_first"
  "$FD" sample-init "$OUT/heldout_ds" --predictor "$PREDICTOR" "${THRESHOLD_ARGS[@]}" --max-per-episode 4 --out "$OUT/init_heldout_spread4"
fi
if has stage1; then
  "$FD" train-policy --out "$OUT/runs/s1" --stage 1 --envs "$ENVS" --workers 2 --iterations 2000 --max-minutes 16 --seed 0
fi
if has stage2; then
  "$FD" train-policy --out "$OUT/runs/s2" --stage 2 --init "$OUT/init_fit" --resume "$OUT/runs/s1/final.pt" \
    --envs "$ENVS" --workers 2 --iterations 5000 --max-minutes "${STAGE2_MINUTES:-65}" --seed 1 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25
fi
if has stage2more; then
  "$FD" train-policy --out "$OUT/runs/s3" --stage 2 --init "$OUT/init_fit" --resume "$OUT/runs/s2/final.pt" \
    --envs "$ENVS" --workers 2 --iterations 5000 --max-minutes 19 --seed 2 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25
fi
RUNS=("$OUT/runs/s1" "$OUT/runs/s2")
[[ -d "$OUT/runs/s3/curve" ]] && RUNS+=("$OUT/runs/s3")
if has stage2tau; then
  # The tau attempt: the shipped actor (stage2more's last) trained on with r_peak_torque, the
  # largest joint load torque (what eval-damage's tau measures; policy/config.py), on: t3,
  # stopped by hand at iteration 800 after selection-state checks, then t4 resumed from it
  # without the entropy bonus (policy std had risen to 1.75).
  "$FD" train-policy --out "$OUT/runs/t3" --stage 2 --init "$OUT/init_fit" --resume "$OUT/runs/s3/final.pt" \
    --envs "$ENVS" --workers 2 --iterations 800 --seed 3 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
  "$FD" train-policy --out "$OUT/runs/t4" --stage 2 --init "$OUT/init_fit" --resume "$OUT/runs/t3/model_800.pt" \
    --envs "$ENVS" --workers 2 --iterations 5000 --max-minutes "${TAU_MINUTES:-70}" --seed 4 --entropy-coef 0 \
    --reward-weight torque=-0.5 --reward-weight joint=-0.25 --reward-weight peak_torque=-3
fi
if has curvetau; then
  # Their selection curve, and the rule fixed before any of their actors was evaluated in
  # full: the lowest tau/tau_damping + f_contact/f_contact_damping among actors with
  # N_illegal <= 10%, else among all; it replaces OUT/chosen.onnx only if it also scores
  # below the actor chosen before (stage2more's last, the curve's first point).
  "$PY" scripts/policy_curve.py "$OUT/init_select" "${RUNS[@]}" "$OUT/runs/t3" "$OUT/runs/t4" \
    --out "$OUT/curve_select_tau" --every 3 \
    --after-steps "$("$PY" -c "import re,sys,pathlib;print(sum(max(int(re.search(r'(\d{10})',p.name).group(1)) for p in pathlib.Path(r,'curve').glob('policy_*.onnx')) for r in sys.argv[1:])-1)" "${RUNS[@]}")"
  "$PY" scripts/pick_actor.py "$OUT/curve_select_tau/curve.csv" --runs t3 t4 --out "$OUT/chosen.onnx" --only-if-better
fi
if has curve; then
  # Selection states: these choose the checkpoint, by a rule fixed before training: the lowest
  # f_contact among checkpoints with N_illegal <= 10%, else the lowest f_contact.
  "$PY" scripts/policy_curve.py "$OUT/init_select" "${RUNS[@]}" --out "$OUT/curve_select" --every 3
  "$PY" - "$OUT" <<'PYEOF'
import csv, shutil, sys
out = sys.argv[1]
rows = list(csv.DictReader(open(f"{out}/curve_select/curve.csv")))
legal = [r for r in rows if float(r["illegal_contact"]) <= 0.10]
pick = min(legal or rows, key=lambda r: float(r["max_contact_force_n"]))
print("chosen:", pick["onnx"], "at", pick["env_steps"], "env steps; f_contact", pick["max_contact_force_n"],
      "N_illegal", pick["illegal_contact"])
shutil.copy(pick["onnx"], f"{out}/chosen.onnx")
PYEOF
fi
if has heldout; then
  POLICY=${POLICY:-$OUT/chosen.onnx}
  "$FD" eval-damage "$OUT/init_heldout_first" --controller damping --controller "$POLICY" --controller policy/pretrained/policy.onnx --out "$OUT/heldout_first"
  "$FD" eval-damage "$OUT/init_heldout_spread4" --controller damping --controller "$POLICY" --controller policy/pretrained/policy.onnx --out "$OUT/heldout_spread4"
  # The held-out curve, reported next to the selection curve (nothing is chosen on it).
  "$PY" scripts/policy_curve.py "$OUT/init_heldout_first" "${RUNS[@]}" --out "$OUT/curve_heldout" --every 3
fi
if has rq3; then
  POLICY=${POLICY:-$OUT/chosen.onnx}
  "$FD" generate "$OUT/fastsac_ds" --policy fastsac --episodes 2048 --seed 20261219
  "$FD" label "$OUT/fastsac_ds"
  # The tuned recipe, calibrated to the paper's FAR on the training split: with the paper's
  # defaults (batch 4096 x 5 epochs, ~10 optimizer steps on 2,048 episodes) the GRU is still
  # underfit and alarms while the robot walks (FAR 16.7% at 0.5, README).
  "$FD" train-predictor "$OUT/fastsac_ds" --out "$OUT/fastsac_predictor" --batch-size 256 --epochs 20 --lr-schedule cosine
  "$FD" eval-predictor "$OUT/fastsac_predictor" "$OUT/fastsac_ds" --target-far 0.04
  "$FD" sample-init "$OUT/fastsac_ds" --predictor "$OUT/fastsac_predictor" --first-alarm --out "$OUT/init_fastsac_first"
  "$FD" eval-damage "$OUT/init_fastsac_first" --controller damping --controller "$POLICY" --controller policy/pretrained/policy.onnx --out "$OUT/fastsac_first"
fi
