"""Speed-accuracy trade-off study: ``python -m studies.tradeoff [--quick] [--jobs N]``."""

from .study import main

__all__ = ["main"]
