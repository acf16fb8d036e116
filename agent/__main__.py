"""``python -m qbfd.agent``: the same as ``qbfd agent``, through the same entry path."""

import sys

from qbfd.cli import main

sys.exit(main(["agent", *sys.argv[1:]]))
