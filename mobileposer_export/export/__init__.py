"""Export of the online step graphs: ONNX (+ ORT mobile form) and Core ML, with manifest and model card."""
