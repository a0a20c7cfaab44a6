# CartPole in the gymnax simulator: the training suite of the sim-to-real example (README,
# 'Gymnasium environments'). Deployment is gymnasium's episode (500 steps, gamma 0.99); five
# assessment start-states from a base policy's rollouts, assessment horizon 25 (with 10, any policy
# that keeps the pole up for 10 steps looks perfect).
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
  threshold: 80.0  # a policy that balances for ~160 steps on average; the uniform-random policy's J is ~20
  rule: lower-bound
  confidence: 0.95
