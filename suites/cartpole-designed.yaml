# Designed by `evagate suite design --suite suites/cartpole.yaml --zoo runs/zoo/cartpole.zoo --budgets 125,500,2000,8000 --horizons 25,50,100 --rollouts 1,4 --pool 24 --max-states 8 --seed 0`: 8 states, H_A 100, M 1 (800 steps per assessment); cross-validated RMSE of J_hat 5.136 over the zoo's fit split (no assessment: 23.66).
name: cartpole-designed
deployment:
  env: gymnax:CartPole-v1
  horizon: 500
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: cartpole-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 40.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/cartpole/cartpole-designed-gate.ckpt
    sha256: c6540cdb28f7dc7c80aa06907279a2bcef9547562292ce56f9f0d2f1bd864d4d
