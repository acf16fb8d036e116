"""``python -m qbfd.diagnoser``: the same as ``qbfd diagnoser``, through the same entry path."""

import sys

from qbfd.cli import main

sys.exit(main(["diagnoser", *sys.argv[1:]]))
