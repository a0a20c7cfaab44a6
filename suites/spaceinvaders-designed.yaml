# Designed by `evagate suite design --suite suites/spaceinvaders.yaml --zoo runs/zoo/spaceinvaders.zoo --budgets 50,200,800,3200 --horizons 10,30,100 --rollouts 1,4 --pool 24 --max-states 8 --seed 0`: 3 states, H_A 100, M 4 (1200 steps per assessment); cross-validated RMSE of J_hat 0.8249 over the zoo's fit split (no assessment: 4.301).
name: spaceinvaders-designed
deployment:
  env: gymnax:SpaceInvaders-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: spaceinvaders-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 4
gate:
  threshold: 6.0
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/spaceinvaders-designed-gate.ckpt
    sha256: 08d04f021a4ce09e2e2920e11dabba077e832ffb50a6490f554525260861f1d3
