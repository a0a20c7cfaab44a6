"""Off-policy evaluation (OPE) baselines: the yardstick the paper measures its predictor against.

`data.py` holds logged trajectories of different lengths, padded; `importance.py` the
importance-sampling family (TIS, WIS, PDIS, WPDIS); `fqe.py` fitted Q-evaluation; `doubly_robust.py`
DR and WDR on FQE's Q; `bootstrap.py` percentile intervals over resampled trajectories.

Padding convention (why lengths need no reshaping): after its last step a trajectory sits in an
absorbing state where the reward is 0, every importance ratio is 1 and every value is 0. Each
estimator is then exactly its textbook form on trajectories of their own lengths.
"""
