"""The entry point of ``python launch.py``: the launcher lives in ``agents/launcher.py``."""

import sys

from agents.launcher import main

if __name__ == "__main__":
    sys.exit(main())
