"""``python -m qbfd``: the same as the ``qbfd`` command."""

import sys

from qbfd.cli import main

sys.exit(main())
