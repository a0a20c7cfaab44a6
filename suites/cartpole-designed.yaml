# Designed by `evagate suite design --suite suites/cartpole.yaml --zoo runs/zoo/cartpole.zoo --budgets 500,2000,4000,8000 --horizons 25,50,100,200 --rollouts 1,2,4 --pool 48 --max-states 20 --deployment-share 0.5 --predictor linear --seed 0`: 12 states, H_A 200, M 2 (4800 steps per assessment); cross-validated RMSE of J_hat 4.634 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 3.474; no assessment: 24.33).
name: cartpole-designed
deployment:
  env: gymnax:CartPole-v1
  horizon: 500
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: cartpole-designed.states.npz
  horizon: 200
  gamma: 1.0
  rollouts_per_state: 2
gate:
  threshold: 40.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/cartpole/cartpole-designed-gate.ckpt
    sha256: 7df4bfa315afb9197c9f172cec3cb33cb00b7e667d357d9be4e19c84743fb2a2
