"""MoDiff in torch: config presets, network, diffusion training, reference sampler, ONNX export (see README.md)."""
