"""`python -m reference_runtime ...`: the torch-free command line (see cli.py)."""

from .cli import main

main()
