"""Measuring a policy in a suite's environments (assessment returns, deployment values, start
states) and fitting predictors to what was measured."""
