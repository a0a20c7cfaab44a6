# Freeway (gymnax MinAtar), the paper's D.1 setting: general trajectory length 200, five
# assessment start-states sampled from a base A2C policy's rollouts, assessment horizon 10.
name: freeway
deployment:
  env: gymnax:Freeway-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: freeway.states.npz
  horizon: 10
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 0.019  # twice the uniform-random policy's J (0.009; benchmarks/results/random-policy.md)
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/freeway-gate.ckpt
    sha256: f847d9fab1b77a3d660e7768d212dd440fb423ef6e7545e311cd3aad23a7fd0e
