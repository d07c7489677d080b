"""``python -m edopipe``: the same command line as the ``edopipe`` script."""

from __future__ import annotations

import sys

from edopipe.cli.app import main

if __name__ == "__main__":
    sys.exit(main())
