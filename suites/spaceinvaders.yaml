# SpaceInvaders (gymnax MinAtar), the paper's D.1 setting: general trajectory length 200, five
# assessment start-states sampled from a base A2C policy's rollouts, assessment horizon 10.
name: spaceinvaders
deployment:
  env: gymnax:SpaceInvaders-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: spaceinvaders.states.npz
  horizon: 10
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 6.0  # twice the uniform-random policy's J (2.991; benchmarks/results/random-policy.md)
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/spaceinvaders-gate.ckpt
    sha256: 3326388c2da5e1e53cd63c32a779de459701b305e2d5776d12cb6ccc8dfbd151
