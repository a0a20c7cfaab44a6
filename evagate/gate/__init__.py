"""The gate: trusted predictor, interval arithmetic (Lemma 3.2, conformal bounds), calibration, assess and compare."""
