"""Policies trained elsewhere, made into bundles: ONNX graphs and safetensors weights (`evagate import`)."""

# The log standard deviations an imported Gaussian policy may have (`--log-std`, a file's `log_std`),
# as every load of an `onnx-gaussian` bundle checks too.
from evagate.nets.policy import LOG_STD_RANGE as LOG_STD_RANGE
from evagate.nets.policy import PROBS_TOLERANCE as PROBS_TOLERANCE
