"""``python -m libero_ivra.cli``: the same command as ``libero-ivra``."""

from libero_ivra.cli.main import main

main()
