name: broken
deployment:
  env: gridworld:deploy-4x4
  horizon: [20
