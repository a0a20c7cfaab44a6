# Designed by `evagate suite design --suite suites/reacher.yaml --zoo runs/zoo/reacher.zoo --budgets 125,500,2000,8000 --horizons 25,50,100 --rollouts 1,4 --pool 24 --max-states 8 --seed 0`: 8 states, H_A 100, M 4 (3200 steps per assessment); cross-validated RMSE of J_hat 0.8407 over the zoo's fit split on the draw of the assessments the states were chosen on (optimistic: no unseen draw was measured for this design; the gate's error on held-out candidates is in benchmarks/results/gate-accuracy.md) (no assessment: 29.28).
name: reacher-designed
deployment:
  env: brax:reacher
  horizon: 1000
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: reacher-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 4
gate:
  threshold: -75.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/brax/reacher-designed-gate.ckpt
    sha256: bd5315228b49d1283396e732b2287ec0b0132fdfc332f281c09fe9df3696c8fe
