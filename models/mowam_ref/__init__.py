"""Python model tooling for mowam: a small PyTorch reference MoWAM, its ONNX bundle
exporter, a numpy/onnxruntime reference sampler, and helpers for tests.

Only `model`, `losses` and `export` need torch; everything else runs in the light test env
(onnxruntime + onnx + numpy).
"""
