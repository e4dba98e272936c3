"""``python -m jaxrt``: the same as the ``jaxrt`` command."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
