# A short-horizon Reacher for tiny training budgets in tests (the shipped suite is suites/reacher.yaml).
name: reacher-short
deployment:
  env: brax:reacher
  horizon: 50
  gamma: 0.99
  query_states: 64
assessment:
  env: same
  start_states: ../../suites/reacher.states.npz
  horizon: 5
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: -100.0
