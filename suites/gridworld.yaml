# The paper's deployment-gating case study (appendix G.1): a 4x4 deployment gridworld gated by
# one-step rollouts in a separate 2x2 assessment gridworld.
name: gridworld
deployment:
  env: gridworld:deploy-4x4
  horizon: 20          # every G.1 path ends within 6 steps
  gamma: 1.0
  query_states: 1      # mu_D is the single start S = (3, 0); the dynamics are deterministic
assessment:
  env: gridworld:assess-2x2
  start_states: [[0, 0], [1, 0], [1, 1]]   # A1, A2, A3
  horizon: 1
  gamma: 1.0
  rollouts_per_state: 1
gate:
  threshold: 0.0
  rule: point          # Eq. 57: deploy only if J_hat > 0
  confidence: 0.95
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/gridworld/predictor.ckpt
    sha256: 22518ee526307f67eeffb7fc055f40dea46e6981d0e64df1605651132549136a
