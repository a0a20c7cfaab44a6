# Designed by `evagate suite design --suite suites/spaceinvaders.yaml --zoo runs/zoo/spaceinvaders.zoo --budgets 600,1600,3200,4096 --horizons 30,100,200 --rollouts 1,2 --pool 48 --max-states 20 --deployment-share 0.5 --predictor linear --gammas 1,0.99 --seed 0`: 10 states, H_A 200, M 2, gamma 0.99 (4000 steps per assessment); cross-validated RMSE of J_hat 0.3876 over the zoo's fit split on a draw of the assessments the search did not see (on the search's own draw: 0.225; no assessment: 4.502).
name: spaceinvaders-designed
deployment:
  env: gymnax:SpaceInvaders-MinAtar
  horizon: 200
  gamma: 0.99
  query_states: 256
assessment:
  env: same
  start_states: spaceinvaders-designed.states.npz
  horizon: 200
  gamma: 0.99
  rollouts_per_state: 2
gate:
  threshold: 6.0
  rule: lower-bound
  confidence: 0.95
  # the split-conformal interval decides: its coverage is measured on held-out candidates
  # (benchmarks/results/gate-accuracy.md); the Lemma 3.2 interval is reported beside it
  interval: conformal
  predictor:  # the trusted predictor that judges candidates here (evagate inspect --sha256 prints its hash)
    path: ../policies/minatar/spaceinvaders-designed-gate.ckpt
    sha256: 2863e336b402087fc816d74c7d5bfb3589ee5e19718eefe00259ff094a9f026c
