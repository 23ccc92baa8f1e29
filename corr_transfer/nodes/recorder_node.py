"""recorder_node: not built yet (see issue tracker)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("recorder_node: not built yet", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
