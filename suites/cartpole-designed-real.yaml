# Sim-to-real with the designed CartPole suite: assessed in the gymnax CartPole simulator from
# suites/cartpole-designed.yaml's twelve start states (H_A 200, M 2), deployed on gymnasium's
# CartPole-v1, the "real" system. policies/cartpole/cartpole-real-gate.ckpt is the predictor fitted
# on suites/cartpole-designed.yaml, calibrated for this suite by
# `evagate calibrate --transfer-from suites/cartpole-designed.yaml` on held-out zoo policies rolled
# out on the real system.
name: cartpole-designed-real
deployment:
  env: gymnasium:CartPole-v1
  horizon: 500
  gamma: 0.99
  query_states: 256
assessment:
  env: gymnax:CartPole-v1
  start_states: cartpole-designed.states.npz
  horizon: 200
  gamma: 1.0
  rollouts_per_state: 2
gate:
  threshold: 40.0
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/cartpole/cartpole-real-gate.ckpt
    sha256: 947a706e17068737bc2c740a9ae8fbcb750f8059d5efa8d6fe575c34194c23a0
