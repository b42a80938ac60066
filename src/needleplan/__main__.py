"""``python -m needleplan``: the command-line interface."""

from needleplan.cli import main

main()
