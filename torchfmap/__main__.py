"""``python -m torchfmap``: the same as the ``torchfmap`` command."""
from .cli import run

if __name__ == "__main__":
    run()
