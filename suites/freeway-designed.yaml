# Designed by `evagate suite design --suite suites/freeway.yaml --zoo runs/zoo/freeway.zoo --budgets 50,200,800,3200 --horizons 10,30,100 --rollouts 1,4 --pool 24 --max-states 8 --seed 0`: 2 states, H_A 100, M 4 (800 steps per assessment); cross-validated RMSE of J_hat 0.03867 over the zoo's fit split (no assessment: 0.3684).
name: freeway-designed
deployment:
  env: gymnax:Freeway-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: freeway-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 4
gate:
  threshold: 0.019
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/freeway-designed-gate.ckpt
    sha256: a63e51a819ffaf2df5a27406f7751247bc4ab5e6dab6e6a276f252184c950f58
