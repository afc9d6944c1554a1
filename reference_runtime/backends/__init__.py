"""Step backends (onnxruntime, the Core ML interpreter) and their per-frame results."""
