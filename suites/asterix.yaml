# Asterix (gymnax MinAtar), the paper's D.1 setting: general trajectory length 200, five
# assessment start-states sampled from a base A2C policy's rollouts, assessment horizon 10.
name: asterix
deployment:
  env: gymnax:Asterix-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: asterix.states.npz
  horizon: 10
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 0.54  # twice the uniform-random policy's J (0.269; benchmarks/results/random-policy.md)
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/asterix-gate.ckpt
    sha256: 569cd8f85cc9cfd737089bec9e8f0040f34ea9fcfc4fd9ac44bdca60dde537f8
