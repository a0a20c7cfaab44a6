# Asterix with a longer, repeated assessment (30 steps, 4 rollouts per start state) than the paper's
# 10-step one: for gating policies from *other* runs with a predictor fitted on a zoo of them
# (`evagate fit`). The paper's suite cannot tell them apart (benchmarks/results/certification.md).
name: asterix-h30
deployment:
  env: gymnax:Asterix-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: asterix.states.npz
  horizon: 30
  gamma: 1.0
  rollouts_per_state: 4
gate:
  threshold: 0.54  # twice the uniform-random policy's J (0.269; benchmarks/results/random-policy.md)
  rule: lower-bound
  confidence: 0.95
