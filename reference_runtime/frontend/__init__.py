"""Device recordings to model input, and the per-frame fault guard."""
