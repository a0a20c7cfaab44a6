# Designed by `evagate suite design --suite suites/breakout.yaml --zoo runs/zoo/breakout.zoo --budgets 50,200,800,3200 --horizons 10,30,100 --rollouts 1,4 --pool 24 --max-states 8 --seed 0`: 5 states, H_A 30, M 4 (600 steps per assessment); cross-validated RMSE of J_hat 0.2009 over the zoo's fit split (no assessment: 1.585).
name: breakout-designed
deployment:
  env: gymnax:Breakout-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: breakout-designed.states.npz
  horizon: 30
  gamma: 1.0
  rollouts_per_state: 4
gate:
  threshold: 0.71
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/breakout-designed-gate.ckpt
    sha256: a448b6fe85d255eb7e33a8676d3aa16355723596ba44c723e11e6a42bacf80f8
