"""``python -m kipode``: runs :func:`kipode.cli.main` (the commands live in :mod:`kipode.cli`)."""

import sys

from kipode.cli import main

if __name__ == "__main__":
    sys.exit(main())
