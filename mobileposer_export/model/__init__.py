"""The networks, their checkpoints and the torch reference backend."""
