# Designed by `evagate suite design --suite suites/cartpole.yaml --zoo runs/zoo/cartpole.zoo --budgets 4000,8000,10000 --horizons 100,200,300,500 --rollouts 1,2,4 --pool 48 --max-states 20 --deployment-share 0.5 --predictor linear --gammas 1,0.99 --seed 0`: 8 states, H_A 300, M 4, gamma 0.99 (9600 steps per assessment); cross-validated RMSE of J_hat 2.349 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 1.602; no assessment: 24.47).
name: cartpole-designed
deployment:
  env: gymnax:CartPole-v1
  horizon: 500
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: cartpole-designed.states.npz
  horizon: 300
  gamma: 0.99
  rollouts_per_state: 4
gate:
  threshold: 40.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/cartpole/cartpole-designed-gate.ckpt
    sha256: d9f676bac911372f8aee49fc00ee548f0d84c3aa8c97f731d12069e6527089c2
