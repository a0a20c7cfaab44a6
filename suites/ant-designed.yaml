# Designed by `evagate suite design --suite suites/ant.yaml --zoo runs/zoo/ant.zoo --budgets 2000,5000,10000,20000 --horizons 25,50,100,200 --rollouts 1,2 --pool 48 --max-states 20 --deployment-share 0.5 --predictor linear --seed 0`: 20 states, H_A 100, M 2 (4000 steps per assessment); cross-validated RMSE of J_hat 9.063 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 5.585; no assessment: 37.86).
name: ant-designed
deployment:
  env: brax:ant
  horizon: 1000
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: ant-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 2
gate:
  threshold: 0.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/brax/ant-designed-gate.ckpt
    sha256: 9ebf034eea2dcf48bf636c474dfa77a8bac282158b8f9ef6ca2a70a1ca0ffb79
