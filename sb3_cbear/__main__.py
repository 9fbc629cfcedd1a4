"""``python -m sb3_cbear``: the command-line interface (see :mod:`sb3_cbear.cli`)."""

import sys

from sb3_cbear.cli import main

if __name__ == "__main__":
    sys.exit(main())
