# Breakout (gymnax MinAtar), the paper's D.1 setting: general trajectory length 200, five
# assessment start-states sampled from a base A2C policy's rollouts, assessment horizon 10.
name: breakout
deployment:
  env: gymnax:Breakout-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: breakout.states.npz
  horizon: 10
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 0.71  # twice the uniform-random policy's J (0.356; benchmarks/results/random-policy.md)
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/breakout-gate.ckpt
    sha256: 9e08a01644ff989d5a934ff34b87cc528fc110f9c2a6b6e60897c0a667c92451
