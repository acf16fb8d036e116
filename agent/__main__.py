"""``python -m agent``: run the host agent (the same as ``qbfd agent``)."""

from __future__ import annotations

import sys

from agent.cli import main

if __name__ == "__main__":
    sys.exit(main())
