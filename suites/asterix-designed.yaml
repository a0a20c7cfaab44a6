# Designed by `evagate suite design --suite suites/asterix.yaml --zoo runs/zoo/asterix.zoo --budgets 50,200,800,3200 --horizons 10,30,100 --rollouts 1,4 --pool 24 --max-states 8 --seed 0`: 8 states, H_A 100, M 4 (3200 steps per assessment); cross-validated RMSE of J_hat 0.1403 over the zoo's fit split (no assessment: 0.4337).
name: asterix-designed
deployment:
  env: gymnax:Asterix-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: asterix-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 4
gate:
  threshold: 0.54
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/asterix-designed-gate.ckpt
    sha256: 192c47b5be5e1fa6bebcb15c6a1dd45b559849f7190cc4de098f46e7d03643ae
