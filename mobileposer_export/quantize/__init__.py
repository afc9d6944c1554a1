"""Quantization of exported step graphs, judged in pose space (degrees, centimetres)."""
