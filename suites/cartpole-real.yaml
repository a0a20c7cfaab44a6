# Sim-to-real (docs/gymnasium.md): the policy is assessed in the gymnax CartPole
# simulator from the same five start states as suites/cartpole.yaml, and deployed on gymnasium's
# CartPole-v1, the "real" system. A predictor fitted on suites/cartpole.yaml is tied to this suite
# by `evagate calibrate --transfer-from suites/cartpole.yaml`, which measures its error on the real
# system with held-out policies.
name: cartpole-real
deployment:
  env: gymnasium:CartPole-v1
  horizon: 500
  gamma: 0.99
  query_states: 256
assessment:
  env: gymnax:CartPole-v1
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
    path: ../policies/cartpole/cartpole-eva.ckpt
    sha256: e295e52a79a4f7ea70c16a2cc4290b2a7e949f3b030eb291cbb56c44c26e9814
