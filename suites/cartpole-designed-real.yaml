# Sim-to-real with the designed CartPole suite: assessed in the gymnax CartPole simulator from
# suites/cartpole-designed.yaml's eight start states (H_A 300, M 4, gamma 0.99), deployed on gymnasium's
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
  horizon: 300
  gamma: 0.99
  rollouts_per_state: 4
gate:
  threshold: 40.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/cartpole/cartpole-real-gate.ckpt
    sha256: 7b639bc8fb6305440129c9334eb05e608b583acc8be287076ffd8c56e85b53f4
