# reacher (Brax, spring backend), the paper's D.2 setting: general trajectory length 1000, five
# assessment start-states sampled from a base A2C policy's rollouts, assessment horizon 25.
name: reacher
deployment:
  env: brax:reacher
  horizon: 1000
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: reacher.states.npz
  horizon: 25
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: -75.0  # between the uniform-random policy's J (-85.1, benchmarks/results/random-policy.md) and a
  # 1M-step A2C's (-66.9, benchmarks/results/brax.md): clearly better than acting at random
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/brax/reacher-gate.ckpt
    sha256: 453202681895769290f96ba70da0859a2f85e9c64f661d56581d5ae160c128b8
