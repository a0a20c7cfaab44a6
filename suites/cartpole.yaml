# CartPole in the gymnax simulator: the training suite of the sim-to-real example
# (docs/gymnasium.md). Deployment is gymnasium's episode (500 steps, gamma 0.99); five
# assessment start-states from a base policy's rollouts, assessment horizon 25 (with 10, any policy
# that keeps the pole up for 10 steps looks perfect; 100 was tried and did worse:
# benchmarks/results/sim-to-real-attempts.md).
name: cartpole
deployment:
  env: gymnax:CartPole-v1
  horizon: 500
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: cartpole.states.npz
  horizon: 25
  gamma: 1.0
  rollouts_per_state: 1
gate:
  # J >= 40: the pole stays up for about 50 steps or more. At 80 (about 160 steps) nothing passes:
  # five 25-step assessments tell CartPole policies apart too little for a tighter bound
  # (benchmarks/results/sim-to-real.md). The uniform-random policy's J is about 20.
  threshold: 40.0
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/cartpole/cartpole-gate.ckpt
    sha256: 30d17a4acd56a1ab89d80c6de32192535998ef77ae25231e6b497988b42b7338
