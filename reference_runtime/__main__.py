"""`python -m reference_runtime ...`: the torch-free command line (see cli.py)."""

from reference_runtime.cli import main

main()
