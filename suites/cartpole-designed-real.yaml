# Sim-to-real with the designed CartPole suite: assessed in the gymnax CartPole simulator from
# suites/cartpole-designed.yaml's eight start states (H_A 100, M 1), deployed on gymnasium's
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
  horizon: 100
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 40.0
  rule: lower-bound
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/cartpole/cartpole-real-gate.ckpt
    sha256: 381b94e99c2634ee519b9ed13021dade9dd19bacb483ba2138cb249b033e532a
