# Designed by `evagate suite design --suite suites/asterix.yaml --zoo runs/zoo/asterix.zoo --budgets 600,1600,3200,4096 --horizons 30,100,200 --rollouts 1,2 --pool 48 --max-states 20 --deployment-share 0.5 --predictor linear --seed 0`: 20 states, H_A 100, M 2 (4000 steps per assessment); cross-validated RMSE of J_hat 0.1528 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 0.07206; no assessment: 0.4268).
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
  rollouts_per_state: 2
gate:
  threshold: 0.54
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/asterix-designed-gate.ckpt
    sha256: 9ed21834348ccbc1bca073084a8b19620101fb0c2735494d3d845b1c8b9c7c09
