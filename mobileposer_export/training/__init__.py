"""Training and fine-tuning the networks."""
