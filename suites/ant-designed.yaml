# Designed by `evagate suite design --suite suites/ant.yaml --zoo runs/zoo/ant.zoo --budgets 8000,16000 --horizons 100 --rollouts 2,4 --pool 64 --max-states 40 --deployment-share 0.5 --predictor linear --seed 0`: 34 states, H_A 100, M 4 (13600 steps per assessment); cross-validated RMSE of J_hat 9.312 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 5.127; no assessment: 65.11).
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
  rollouts_per_state: 4
gate:
  threshold: 0.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/brax/ant-designed-gate.ckpt
    sha256: 56ab2e1cabdd3bd7a4a8da1ce4dd76142993af1292271bd4e642a4ff99facb7a
