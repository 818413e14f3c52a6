"""Stage "protect": what happens after a fall is detected.

`controllers` (baselines and an exported protective policy under one interface),
`rollout` (the 40-step protective episode and its damage), `init_states`
(`falldata sample-init`), `eval_damage` (`falldata eval-damage`), `closed_loop`
(`falldata simulate --protect`: the predictor and the protective controller on the
simulator's action hook).
"""
