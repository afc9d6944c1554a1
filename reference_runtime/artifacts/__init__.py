"""Reading artifacts: the hash-checked manifest, model cards, measured precision."""
