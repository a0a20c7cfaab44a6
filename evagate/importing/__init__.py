"""Policies trained elsewhere, made into bundles: ONNX graphs and safetensors weights (`evagate import`)."""
