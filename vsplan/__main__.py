"""``python -m vsplan`` runs the command line."""

from vsplan.cli import main

main()
