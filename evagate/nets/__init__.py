"""The networks: policy kinds and the value predictor (appendix B)."""
