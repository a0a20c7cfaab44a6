"""Policies trained elsewhere, made into bundles: ONNX graphs and safetensors weights (`evagate import`)."""

# The log standard deviations an imported Gaussian policy may have (`--log-std`, a file's `log_std`):
# exp(20) is already 4.9e8; beyond it the actions are noise, or the standard deviation is 0 or inf.
LOG_STD_RANGE = (-20.0, 20.0)
