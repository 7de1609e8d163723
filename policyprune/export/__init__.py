"""Whole-sampler export to ONNX Runtime and Core ML."""
