"""``python -m benchmarks [--quick] [--out FILE]``: the bench (:mod:`benchmarks.bench`)."""

import sys

from benchmarks.bench import main

if __name__ == "__main__":
    sys.exit(main())
