"""dpmtl launcher (placeholder until the runtime lands)."""

import sys


def main(argv: list[str] | None = None) -> int:
    print("dpmtl: the runtime is not built yet")
    return 0


if __name__ == "__main__":
    sys.exit(main())
