"""``python -m diagnoser``: the same as ``qbfd diagnoser``."""

import sys

from common.cli import main

sys.exit(main(["diagnoser", *sys.argv[1:]]))
