name: missing-npz
deployment:
  env: gridworld:deploy-4x4
  horizon: 20
  gamma: 1.0
  query_states: 1
assessment:
  env: gridworld:assess-2x2
  start_states: missing.states.npz
  horizon: 1
  gamma: 1.0
gate:
  threshold: 0.0
  rule: point
