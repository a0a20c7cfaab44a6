# halfcheetah (Brax, spring backend), the paper's D.2 setting: general trajectory length 1000, five
# assessment start-states sampled from a base A2C policy's rollouts, assessment horizon 25.
name: halfcheetah
deployment:
  env: brax:halfcheetah
  horizon: 1000
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: halfcheetah.states.npz
  horizon: 25
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 20.0  # a policy that runs forward earns more than 20; the uniform-random policy's J is
  # -4.2 (benchmarks/results/random-policy.md), fresh networks' -15 to -9 (the HalfCheetah zoo)
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/brax/halfcheetah-gate.ckpt
    sha256: 9a3da9aeca6b5d086a9cc250b4e239545c403b16c12750e593ef8891d8b19f7a
