"""``python -m qbfd.web``: the same as ``qbfd web``, through the same entry path."""

import sys

from qbfd.cli import main

sys.exit(main(["web", *sys.argv[1:]]))
