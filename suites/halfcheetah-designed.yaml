# Designed by `evagate suite design --suite suites/halfcheetah.yaml --zoo runs/zoo/halfcheetah.zoo --budgets 2000,4000,8000,16000 --horizons 25,50,100 --rollouts 1,2 --pool 64 --max-states 40 --deployment-share 0.5 --predictor linear --seed 0`: 30 states, H_A 100, M 2 (6000 steps per assessment); cross-validated RMSE of J_hat 6.043 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 3.231; no assessment: 36.78).
name: halfcheetah-designed
deployment:
  env: brax:halfcheetah
  horizon: 1000
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: halfcheetah-designed.states.npz
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 2
gate:
  threshold: 20.0  # a policy that runs forward earns more than 20; the uniform-random policy's J is
  # -4.2 (benchmarks/results/random-policy.md), fresh networks' -15 to -9 (the HalfCheetah zoo)
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/brax/halfcheetah-designed-gate.ckpt
    sha256: 43a0af79721a11ef1d083ccf682fc7f008431e4ddfb8178468090f06f264abc3
