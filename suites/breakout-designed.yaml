# Designed by `evagate suite design --suite suites/breakout.yaml --zoo runs/zoo/breakout.zoo --budgets 600,1600,3200,4096 --horizons 30,100,200 --rollouts 1,2 --pool 48 --max-states 20 --deployment-share 0.5 --predictor linear --seed 0`: 16 states, H_A 100, M 2 (3200 steps per assessment); cross-validated RMSE of J_hat 0.1942 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 0.06558; no assessment: 1.674).
name: breakout-designed
deployment:
  env: gymnax:Breakout-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: breakout-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 2
gate:
  threshold: 0.71
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/breakout-designed-gate.ckpt
    sha256: 6730c2c91f733e1784143b26bf829f8b31593a7392d903a31393c1b9966fe16b
