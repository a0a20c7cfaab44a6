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
    sha256: 54966932399402267ec533284e5e73c1272ed1787d7a1dbc3629d1995d15d393
