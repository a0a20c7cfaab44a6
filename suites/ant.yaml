# ant (Brax, spring backend), the paper's D.2 setting: general trajectory length 1000, five
# assessment start-states sampled from a base A2C policy's rollouts, assessment horizon 25.
name: ant
deployment:
  env: brax:ant
  horizon: 1000
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: ant.states.npz
  horizon: 25
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 0.0  # above the uniform-random policy's J (-31.8, benchmarks/results/random-policy.md), which
  # falls and pays for its control; a policy that stays up and moves earns more than 0
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/brax/ant-gate.ckpt
    sha256: 97534015a0af2efebb00d286aefbdf415ea5b34f97de85d571f3df75078447fc
