# Shared by the protective-policy fine-tune scripts (tau_finetune.sh, tau_continue.sh,
# kp_finetune.sh, std_finetune.sh, std_continue.sh, touch_finetune.sh): each sets DEFAULT_STEPS
# and sources this with its arguments (OUT_DIR [STEP...]).
set -euo pipefail
OUT=${1:?usage: $0 OUT_DIR [STEP...]   steps: $DEFAULT_STEPS (default: all)}
shift
STEPS=${*:-$DEFAULT_STEPS}
FD=${FALLDATA:-.venv/bin/falldata}
PY=${PYTHON:-.venv/bin/python}
# The incumbent: the policy shipped when the script ran. To reproduce the runs of 2026-12-16/17,
# give the one before them: git show 9a17fda:policy/pretrained/policy.onnx > prev.onnx; SHIPPED=prev.onnx
SHIPPED=${SHIPPED:-policy/pretrained/policy.onnx}
has() { [[ " $STEPS " == *" $1 "* ]]; }

# select_pick RUNS CURVE_DIR PICK_ONNX [pick_actor.py flags]: every third save interval's actor of
# runs/RUN for each RUN of RUNS (one name, or several quoted: "a b" for a run and its continuation;
# every EVERY-th, if set; and each run's last), with the shipped actor as the curve's first row, on
# the selection states against damping mode; then the fixed rule of scripts/pick_actor.py over
# them all. When the rule picks nothing, it says so and the script goes on (heldout then evaluates
# the shipped actor).
select_pick() {
  local -a runs
  read -r -a runs <<< "$1"
  local curve=$2 pick=$3
  shift 3
  mkdir -p "$OUT/runs/shipped/curve"
  cp "$SHIPPED" "$OUT/runs/shipped/curve/policy_0000000000.onnx"
  "$PY" scripts/policy_curve.py "$OUT/init_select" "$OUT/runs/shipped" "${runs[@]/#/$OUT/runs/}" --out "$curve" \
    --every "${EVERY:-3}"
  "$PY" scripts/pick_actor.py "$curve/curve.csv" --runs "${runs[@]}" --out "$pick" "$@" \
    || echo "select: no actor of ${runs[*]} was picked"
}

# heldout_data NAME SEED: a new 2,048-episode dataset OUT/NAME_ds and its first-alarm states
# OUT/init_NAME_first under OUT/predictor.
heldout_data() {
  "$FD" generate "$OUT/$1_ds" --episodes 2048 --seed "$2"
  "$FD" sample-init "$OUT/$1_ds" --predictor "$OUT/predictor" --first-alarm --out "$OUT/init_$1_first"
}

# heldout_eval NAME PICK_ONNX: damping, the shipped actor and the pick (if one was picked) on
# OUT/init_NAME_first, into OUT/NAME_first.
heldout_eval() {
  local controllers=(--controller damping --controller "$SHIPPED")
  [[ -f "$2" ]] && controllers+=(--controller "$2")
  "$FD" eval-damage "$OUT/init_$1_first" "${controllers[@]}" --out "$OUT/$1_first"
}

# gated_steps RUN CURVE_DIR PICK_ONNX NAME SEED: the select, data and heldout steps of a fine-tune
# judged by the N_illegal-gated rule (--illegal-gate --only-if-better) and reported on a new
# held-out dataset NAME with seed SEED.
gated_steps() {
  if has select; then
    select_pick "$1" "$2" "$3" --illegal-gate --only-if-better
  fi
  if has data; then
    heldout_data "$4" "$5"
  fi
  if has heldout; then
    heldout_eval "$4" "$3"
  fi
}
