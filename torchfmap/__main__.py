"""``python -m torchfmap``: the same as the ``torchfmap`` command."""
import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
